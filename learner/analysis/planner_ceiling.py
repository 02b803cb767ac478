"""Can the planner's decisions be told from a bodyguard's observation?

`learner planner-dump` plays `shield` and writes, for every bodyguard at every step, its
observation and what each of the planner's candidate movements would add to the team's
return in its place. The planner leaves `shield` where the best candidate gains more than a
margin; an actor imitating it learns none of those decisions (docs/results/notes.md,
hypothesis 22). This fits an MLP from the observation to (1) whether the planner leaves
`shield` here, and (2) on the states where it does, which candidate it takes, and scores both
on held-out states: the last fifth of the file, whole episodes the fit never saw. A network
acting on the observation can imitate the planner only as well as these classifiers tell its
decisions. `--fit-share` fits on a share of the rest, for a learning curve, and
`--symmetries` fits *which way* under the square's eight symmetries as well, each an exact
image of a state with its candidate moved the same way (hypothesis 23).

Run with the Python that deploy/setup.sh installs libtorch with (it has torch):
    ~/.cache/bodyguard/torch-*/bin/python learner/analysis/planner_ceiling.py DIR/planner.safetensors
"""
import argparse

import torch

from dumps import load, mlp, standardise, symmetric

parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
parser.add_argument('dump', help='a planner-dump file (planner.safetensors)')
parser.add_argument('--margin', type=float, default=0.05, help='the gain a candidate must beat shield by')
parser.add_argument('--epochs', type=int, default=15)
parser.add_argument('--batch', type=int, default=1024)
parser.add_argument('--hidden', type=int, default=256)
parser.add_argument('--fit-share', type=float, default=1.0,
                    help='the share of the first four fifths fitted on, from its start (the held-out fifth stays)')
parser.add_argument('--which-only', action='store_true', help="fit 'which way' alone, which is quick")
parser.add_argument('--symmetries', action='store_true',
                    help="fit 'which way' on each state under the square's eight symmetries as well")
args = parser.parse_args()
if not 0 < args.fit_share <= 1:
    parser.error('--fit-share must be in (0, 1]')
torch.set_num_threads(1)
torch.manual_seed(0)


def auc(score, label):
    """The probability that a random positive scores above a random negative."""
    order = score.argsort()
    ranks = torch.empty_like(score)
    ranks[order] = torch.arange(1, len(score) + 1, dtype=score.dtype)
    positives = label.sum()
    negatives = len(label) - positives
    return float((ranks[label].sum() - positives * (positives + 1) / 2) / (positives * negatives))


def fit(x, y, classes, scored):
    """An MLP from x to y (class indices), its logits on `scored`."""
    scored, x = standardise(scored, x), standardise(x, x)
    net = mlp(x.shape[1], args.hidden, classes)
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3, weight_decay=1e-4)
    for _ in range(args.epochs):
        for batch in torch.randperm(len(x)).split(args.batch):
            loss = torch.nn.functional.cross_entropy(net(x[batch]), y[batch])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        return net(scored)


d = load(args.dump)
obs, gain = d['obs'], d['gain'].double()
m = obs.shape[0]
held_out = torch.arange(m) >= int(0.8 * m)
fitted = torch.arange(m) < int(0.8 * m * args.fit_share)
best_gain, best = gain.max(1)
leaves = best_gain > args.margin
print(f"{m} bodyguard-steps; the planner leaves shield on {100 * leaves.double().mean():.1f}% "
      f"(margin {args.margin}); mean best gain where it does {best_gain[leaves].mean():.3f}")

print(f"fitted on {int(fitted.sum())} of them, {int((fitted & leaves).sum())} where it leaves")
if not args.which_only:
    logits = fit(obs[fitted], leaves[fitted].long(), 2, obs)
    score = (logits[:, 1] - logits[:, 0]).double()
    print(f"(1) leaves shield here? AUC on the states fitted {auc(score[fitted], leaves[fitted]):.3f}, "
          f"held out {auc(score[held_out], leaves[held_out]):.3f} (0.5: no better than chance)")

rows = leaves
x, y = obs[rows & fitted], best[rows & fitted]
if args.symmetries:
    x, y = symmetric(x, y)
logits = fit(x, y, gain.shape[1], obs[rows])
chosen = logits.argmax(1)
hit = chosen == best[rows]
majority = torch.bincount(best[rows & fitted]).argmax()
test = held_out[rows]
g = gain[rows][test]
realised = g.gather(1, chosen[test].unsqueeze(1)).mean()
print(f"(2) which candidate, where it leaves: accuracy on the states fitted {hit[fitted[rows]].double().mean():.3f}, "
      f"held out {hit[test].double().mean():.3f}; the commonest candidate alone "
      f"{(best[rows & held_out] == majority).double().mean():.3f}")
print(f"    the gain held out, where it leaves: the best candidate's {g.max(1).values.mean():.3f}, the predicted "
      f"one's {realised:.3f}, the commonest one's {g[:, majority].mean():.3f}")

