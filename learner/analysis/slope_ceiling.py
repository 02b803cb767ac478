"""How much of the world's slope of the return does a smooth function of the state predict?

Fits an MLP by plain regression from what a bodyguard's critic reads (its own observation, with
its own action, or the whole team's) to the world's slope of its return in its movement, as
`learner slope-follow --dump` writes it, and scores it on held-out states: the last fifth of the
file, whole episodes the fit never saw. A critic's slope in the action can at best be such a
function, so this bounds what any critic of these inputs and this form could give the policy
gradient. The ceiling is the agreement of two measurements of the same state's slope in two
futures of the world (the file's `slope_other_future`): a predictor that knew the part of the
slope the present decides would correlate with one measurement by about its square root.
docs/results/notes.md, hypothesis 18, has the figures and the commands.

Run with the Python that deploy/setup.sh installs libtorch with (it has torch):
    ~/.cache/bodyguard/torch-*/bin/python learner/analysis/slope_ceiling.py DIR/slopes.safetensors
"""
import argparse

import torch

from dumps import load, mlp, standardise

parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
parser.add_argument('dump', help='a slope-follow --dump file (slopes.safetensors)')
parser.add_argument('--epochs', type=int, default=30)
parser.add_argument('--hidden', type=int, default=256)
args = parser.parse_args()
torch.set_num_threads(1)
torch.manual_seed(0)


def correlation(p, y):
    p, y = p.flatten() - p.mean(), y.flatten() - y.mean()
    return float((p * y).sum() / (p.norm() * y.norm() + 1e-12))


d = load(args.dump)
slope, other = d['slope'], d['slope_other_future']
m = slope.shape[0]
cut = int(0.8 * m)
size = slope.abs().flatten().quantile(torch.tensor([0.5, 0.9, 0.99])).tolist()
print(f"{m} states; |slope| median {size[0]:.2g}, 90th percentile {size[1]:.2g}, 99th {size[2]:.2g}")
ceiling = correlation(slope[cut:], other[cut:])
print(f"held-out states: the slope in two futures of the world, correlation {ceiling:.3f} "
      f"(a perfect predictor of the present's part: about {max(ceiling, 0) ** 0.5:.3f})")

inputs = {
    'own observation': d['obs'][:, 0],
    'own observation and action (a local critic)': torch.cat([d['obs'][:, 0], d['act'][:, 0]], 1),
    "the team's, from its own (a global critic)": torch.cat([d['obs'].flatten(1), d['act'].flatten(1)], 1),
}
for name, x in inputs.items():
    x = standardise(x, x[:cut])
    net = mlp(x.shape[1], args.hidden, 2)
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
    scores = []
    for epoch in range(args.epochs):
        for batch in torch.randperm(cut).split(256):
            loss = (net(x[batch]) - slope[batch]).square().mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        with torch.no_grad():
            fitted, held_out = net(x[:cut]), net(x[cut:])
        scores.append((correlation(held_out, slope[cut:]), correlation(held_out, other[cut:]),
                       correlation(fitted, slope[:cut])))
    best = max(range(len(scores)), key=lambda k: scores[k][0])
    last = scores[-1]
    print(f"{name}: held-out correlation {last[0]:.3f} (other future {last[1]:.3f}; fitted states {last[2]:.3f}); "
          f"best epoch {best + 1}: {scores[best][0]:.3f}")
