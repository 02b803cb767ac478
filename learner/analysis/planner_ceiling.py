"""Can the planner's decisions be told from a bodyguard's observation?

`learner planner-dump` plays `shield` and writes, for every bodyguard at every step, its
observation and what each of the planner's candidate movements would add to the team's
return in its place. The planner leaves `shield` where the best candidate gains more than a
margin; an actor imitating it learns none of those decisions (docs/results/notes.md,
hypothesis 22). This fits an MLP from the observation to (1) whether the planner leaves
`shield` here, and (2) on the states where it does, which candidate it takes, and scores both
on held-out states: the last fifth of the file, whole episodes the fit never saw. A network
acting on the observation can imitate the planner only as well as these classifiers tell its
decisions.

Run with the Python that deploy/setup.sh installs libtorch with (it has torch):
    ~/.cache/bodyguard/torch-*/bin/python learner/analysis/planner_ceiling.py DIR/planner.safetensors
"""
import argparse

import torch

from dumps import load, mlp, standardise

parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
parser.add_argument('dump', help='a planner-dump file (planner.safetensors)')
parser.add_argument('--margin', type=float, default=0.05, help='the gain a candidate must beat shield by')
parser.add_argument('--epochs', type=int, default=15)
parser.add_argument('--batch', type=int, default=1024)
parser.add_argument('--hidden', type=int, default=256)
args = parser.parse_args()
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


def fit(x, y, classes, train):
    """An MLP from x to y (class indices) fitted on `train`, its logits on every row."""
    x = standardise(x, x[train])
    net = mlp(x.shape[1], args.hidden, classes)
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3, weight_decay=1e-4)
    rows = train.nonzero().flatten()
    for _ in range(args.epochs):
        for batch in rows[torch.randperm(len(rows))].split(args.batch):
            loss = torch.nn.functional.cross_entropy(net(x[batch]), y[batch])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        return net(x)


d = load(args.dump)
obs, gain = d['obs'], d['gain'].double()
m = obs.shape[0]
held_out = torch.arange(m) >= int(0.8 * m)
best_gain, best = gain.max(1)
leaves = best_gain > args.margin
print(f"{m} bodyguard-steps; the planner leaves shield on {100 * leaves.double().mean():.1f}% "
      f"(margin {args.margin}); mean best gain where it does {best_gain[leaves].mean():.3f}")

logits = fit(obs, leaves.long(), 2, ~held_out)
score = (logits[:, 1] - logits[:, 0]).double()
print(f"(1) leaves shield here? AUC on the states fitted {auc(score[~held_out], leaves[~held_out]):.3f}, "
      f"held out {auc(score[held_out], leaves[held_out]):.3f} (0.5: no better than chance)")

rows = leaves
logits = fit(obs[rows], best[rows], gain.shape[1], ~held_out[rows])
chosen = logits.argmax(1)
hit = chosen == best[rows]
majority = torch.bincount(best[rows & ~held_out]).argmax()
test = held_out[rows]
g = gain[rows][test]
realised = g.gather(1, chosen[test].unsqueeze(1)).mean()
print(f"(2) which candidate, where it leaves: accuracy on the states fitted {hit[~test].double().mean():.3f}, "
      f"held out {hit[test].double().mean():.3f}; the commonest candidate alone "
      f"{(best[rows & held_out] == majority).double().mean():.3f}")
print(f"    the gain held out, where it leaves: the best candidate's {g.max(1).values.mean():.3f}, the predicted "
      f"one's {realised:.3f}, the commonest one's {g[:, majority].mean():.3f}")
