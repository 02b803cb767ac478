"""Regress what every one of the planner's candidates gains, instead of classifying which one it
takes (docs/results/notes.md, hypothesis 43): the classifier of planner_distil.py learns which
candidate is best and not by how much, nor what a wrong one loses.

The network predicts each candidate's gain on shield's movement from the bodyguard's
observation (squared error, the states where the planner keeps shield's movement fitted at
`--keep-share` of their number and weighed back up by its inverse, under the square's eight
symmetries). It is written as planner_distil.py's networks are, so that `learner distil-eval`
and `distilled:NET@T` play it: logit 0 ("keep shield's") is fixed at zero and the candidates'
logits are `--sharpness` times their predicted gains, so P(leave) > T is a threshold on the
predicted gains, and the candidate taken is the one predicted to gain most. Its held-out
report is planner_distil.py's.

    ~/.cache/bodyguard/torch-*/bin/python learner/analysis/planner_regress.py D/planner.safetensors [MORE] --out NET.safetensors
"""
import argparse

import torch

from dumps import (CANDIDATES, SQUARE, SetChooser, candidate_image, chooser_tensors, crowd_shared_standardisation,
                   fit_arguments, images, mlp, parse_fit_arguments, planner_states, report_choices, save, train)

parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
fit_arguments(parser)
parser.add_argument('--sharpness', type=float, default=40.0, help='logit per unit of predicted gain')
parser.add_argument('--sets', action='store_true',
                    help="read the crowd as a set (dumps.SetChooser, hypothesis 46) instead of the flat network")
parser.add_argument('--phi-hidden', type=int, default=64, help="with --sets: the units of each bystander's network")
args = parse_fit_arguments(parser)

obs, gain, held_out, label, fitted = planner_states(args.dumps, args.margin, args.keep_share)
x0, g0 = obs[fitted], gain[fitted]
w0 = torch.where(label[fitted] > 0, 1.0, 1.0 / args.keep_share)
steps = len(obs)
held_obs, held_gain, held_label = obs[held_out], gain[held_out], label[held_out]
del obs, gain, label  # the fitted rows' images need the room
gs = []
for g in SQUARE:
    moved = torch.empty_like(g0)
    moved[:, candidate_image(g)] = g0  # candidate k's gain is g · k's under the symmetry
    gs.append(moved)
x, target, weight = images(x0), torch.cat(gs), w0.repeat(len(SQUARE))
del x0, gs
if args.sets:
    mean, std = crowd_shared_standardisation(x)
else:
    mean, std = x.mean(0), x.std(0) + 1e-6
x.sub_(mean).div_(std)
print(f"{steps} bodyguard-steps; fitting {len(x)} rows ({len(x) // len(SQUARE)} states)")

if args.sets:
    net = SetChooser(x.shape[1], args.phi_hidden, args.hidden, len(CANDIDATES))
else:
    net = mlp(x.shape[1], args.hidden, len(CANDIDATES))
train(net, len(x), lambda batch: (weight[batch, None] * (net(x[batch]) - target[batch]) ** 2).mean(),
      args.epochs, args.batch, what='weighted squared error')

# Written as a classifier over ten choices: logit 0 is zero, the others sharpness × gain.
last = net.rho1 if args.sets else net[-1]
classifier = torch.nn.Linear(last.in_features, 1 + len(CANDIDATES))
with torch.no_grad():
    classifier.weight.copy_(torch.cat([torch.zeros(1, last.in_features), args.sharpness * last.weight]))
    classifier.bias.copy_(torch.cat([torch.zeros(1), args.sharpness * last.bias]))
    if args.sets:
        net.rho1 = classifier
    else:
        net[-1] = classifier
    logits = torch.cat([net((part - mean) / std) for part in held_obs.split(1 << 16)])
    predicted = logits[:, 1:] / args.sharpness
    print(f"held out: squared error {((predicted - held_gain) ** 2).mean():.5f} "
          f"(predicting zero: {(held_gain ** 2).mean():.5f})")
print("held out: ", end='')
report_choices(logits, held_gain, held_label, thresholds=(0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99))

save(args.out, chooser_tensors(net, mean, std))
print(f"wrote {args.out}")
