"""Distil the planner's decisions into a network that acts on a bodyguard's observation.

`learner planner-dump` writes each bodyguard-step's observation and what each of the planner's
candidate movements would gain in its place. This fits one classifier over ten choices,
"keep shield's movement" and the nine candidates, the label being the candidate the planner
takes (the best, where it beats shield by the margin) or shield's. States are fitted under the
square's eight symmetries as well (planner_ceiling.py: fitting 24,000 episodes, the held-out
accuracy of *which way* is 0.27 without them and 0.33 with them), and only a share of the states where the
planner keeps shield's movement is fitted, its prior restored by a logit offset that the
written network carries. The last fifth of each file (whole episodes) is held out.

Writes NET.safetensors for `learner distil-eval --net NET.safetensors`, which plays the
network in closed loop: the observation is standardised by `mean` and `std`, then
`l0`, ReLU, `l1`, ReLU, `l2` give the logits (index 0: shield's movement, then
planner.rs's CANDIDATES in order). With `--sets` the network reads the crowd as a set
(dumps.SetChooser: each bystander through one shared network, summed and maxed; hypothesis 46),
and every bystander slot shares one standardisation; `--sets --attention` lets the bystanders
attend to one another between that network's layers (dumps.AttentionChooser, hypothesis 49, the
classifier configs/mall.toml plays); `--attention-layers 2` attends again before a third layer
of that network (hypothesis 53: better on the same labels, on the ring, at 1.8 times the cost;
hypothesis 56: on the four dumps, the best fit held out and no better in closed loop).

    ~/.cache/bodyguard/torch-*/bin/python learner/analysis/planner_distil.py D/planner.safetensors [MORE] --out NET.safetensors
"""
import argparse
import math

import torch

from dumps import (CANDIDATES, AttentionChooser, SetChooser, chooser_tensors, crowd_shared_standardisation, fit_arguments, mlp,
                   parse_fit_arguments, planner_states, report_choices, save, symmetric, train)

parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
fit_arguments(parser)
parser.add_argument('--no-symmetries', action='store_true')
parser.add_argument('--gain-weighted', action='store_true',
                    help="weigh each departure's cross-entropy by what its best candidate gains, over the mean "
                         "such gain (hypothesis 42: does the fit gain from knowing how much a decision is worth?)")
parser.add_argument('--sets', action='store_true',
                    help="read the crowd as a set (dumps.SetChooser, hypothesis 46) instead of the flat network")
parser.add_argument('--attention', action='store_true',
                    help="with --sets: bystanders attend over one another before φ's second layer "
                         "(dumps.AttentionChooser, hypothesis 49)")
parser.add_argument('--phi-hidden', type=int, default=64, help="with --sets: the units of each bystander's network")
parser.add_argument('--heads', type=int, default=1,
                    help="with --attention: attention heads, each with keys of 32 (hypothesis 50)")
parser.add_argument('--attention-layers', type=int, default=1,
                    help="with --attention: layers of φ, each after an attention over the last one's units (hypothesis 53)")
args = parse_fit_arguments(parser)
if args.attention and not args.sets:
    parser.error('--attention needs --sets')
if args.heads < 1 or (args.heads > 1 and not args.attention):
    parser.error('--heads takes a count of at least 1, and more than 1 needs --attention')
if args.attention_layers < 1 or (args.attention_layers > 1 and not args.attention):
    parser.error('--attention-layers takes a count of at least 1, and more than 1 needs --attention')

obs, gain, held_out, label, fitted = planner_states(args.dumps, args.margin, args.keep_share)
x, y = obs[fitted], label[fitted]
weight = None
if args.gain_weighted:
    best_gain = gain[fitted].max(1).values
    weight = torch.ones(len(y))
    weight[y > 0] = best_gain[y > 0] / best_gain[y > 0].mean()
steps, leaves = len(obs), (label > 0).double().mean()
held_obs, held_gain, held_label = obs[held_out], gain[held_out], label[held_out]
del obs, gain, label  # the fitted rows' images need the room
if not args.no_symmetries:
    x, y = symmetric(x, y, fixed=1)
    if weight is not None:
        weight = weight.repeat(len(x) // len(weight))
if args.sets:
    mean, std = crowd_shared_standardisation(x)
else:
    mean, std = x.mean(0), x.std(0) + 1e-6
x.sub_(mean).div_(std)
print(f"{steps} bodyguard-steps, the planner leaves shield on {100 * leaves:.1f}%; "
      f"fitting {len(x)} rows ({len(x) // (1 if args.no_symmetries else 8)} states)")

if args.attention:
    net = AttentionChooser(x.shape[1], args.phi_hidden, args.hidden, 1 + len(CANDIDATES), heads=args.heads,
                           layers=args.attention_layers)
elif args.sets:
    net = SetChooser(x.shape[1], args.phi_hidden, args.hidden, 1 + len(CANDIDATES))
else:
    net = mlp(x.shape[1], args.hidden, 1 + len(CANDIDATES))


def loss_of(batch):
    if args.gain_weighted:
        losses = torch.nn.functional.cross_entropy(net(x[batch]), y[batch], reduction='none')
        return (weight[batch] * losses).mean()
    # The plain mean, as the committed chooser was fitted (the same sum's order).
    return torch.nn.functional.cross_entropy(net(x[batch]), y[batch])


train(net, len(x), loss_of, args.epochs, args.batch)

# The states where the planner keeps shield's movement were fitted at keep_share of their
# number: adding log(1 / keep_share) to that logit restores their prior.
with torch.no_grad():
    (net.rho1 if args.sets else net[-1]).bias[0] += math.log(1 / args.keep_share)
    logits = torch.cat([net((part - mean) / std) for part in held_obs.split(1 << 16)])
print("held out: ", end='')
report_choices(logits, held_gain, held_label)

save(args.out, chooser_tensors(net, mean, std))
print(f"wrote {args.out}")
