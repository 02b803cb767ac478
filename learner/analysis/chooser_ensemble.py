"""Average the logits of several choosers planner_distil.py wrote, as one network of the same
form, so that `distilled:NET@T` plays the ensemble without a change to the Rust side
(docs/results/notes.md, hypothesis 45).

Each member's standardisation is folded into its first layer, which then reads the first
member's; the layers are stacked side by side (block-diagonal after the first) and the last
one averages the members' logits. The members must have the same number of layers.

    ~/.cache/bodyguard/torch-*/bin/python learner/analysis/chooser_ensemble.py A.safetensors B.safetensors [MORE] --out NET.safetensors
"""
import argparse

import torch

from dumps import chooser_logits, load, save

parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
parser.add_argument('members', nargs='+', help="choosers (planner_distil.py's --out)")
parser.add_argument('--out', required=True)
args = parser.parse_args()

nets = [load(path) for path in args.members]
if any('phi0.weight' in net for net in nets):
    raise SystemExit('chooser_ensemble.py: averages flat choosers only (a --sets chooser reads the crowd as a set)')
depths = {len({k.split('.')[0] for k in net if k.startswith('l')}) for net in nets}
if len(depths) != 1:
    raise SystemExit(f'chooser_ensemble.py: the members have different depths ({sorted(depths)})')
depth = depths.pop()
mean, std = nets[0]['mean'], nets[0]['std']
out = {'mean': mean, 'std': std}
for i in range(depth):
    weights, biases = [], []
    for net in nets:
        w, b = net[f'l{i}.weight'], net[f'l{i}.bias']
        if i == 0:
            # x_member = (o − m_member) / s_member = (x · s + m − m_member) / s_member
            w, b = w * (std / net['std']), b + w @ ((mean - net['mean']) / net['std'])
        weights.append(w)
        biases.append(b)
    if i + 1 == depth:
        # The last layer averages: over the shared input if it is also the first, else over
        # the members' hidden units side by side.
        joined = torch.stack(weights).mean(0) if depth == 1 else torch.cat(weights, dim=1) / len(nets)
        out[f'l{i}.weight'], out[f'l{i}.bias'] = joined, torch.stack(biases).mean(0)
    elif i == 0:
        out['l0.weight'], out['l0.bias'] = torch.cat(weights), torch.cat(biases)
    else:
        out[f'l{i}.weight'], out[f'l{i}.bias'] = torch.block_diag(*weights), torch.cat(biases)

# The ensemble's logits are the members' mean, to rounding.
probe = mean + std * torch.randn(64, len(mean))
expected = torch.stack([chooser_logits(net, probe) for net in nets]).mean(0)
error = (chooser_logits(out, probe) - expected).abs().max().item()
assert error < 1e-3, f'the ensemble is off the members by {error}'
save(args.out, out)
print(f'wrote {args.out}: {len(nets)} members, {depth} layers, largest error on 64 probes {error:.1e}')
