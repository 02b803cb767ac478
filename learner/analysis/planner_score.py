"""Score a chooser planner_distil.py wrote on the states of other planner dumps, without
refitting it: does it take the planner's decisions as well in the states another team visits
(e.g. its own, from `learner planner-dump --policy distilled:NET@T`) as in shield's?
(docs/results/notes.md, hypothesis 42.)

    ~/.cache/bodyguard/torch-*/bin/python learner/analysis/planner_score.py NET.safetensors D/planner.safetensors [MORE]
"""
import argparse

import torch

from dumps import chooser_logits, load, planner_labels, report_choices

parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
parser.add_argument('net', help="a chooser (planner_distil.py's --out)")
parser.add_argument('dumps', nargs='+', help='planner-dump files (planner.safetensors), each scored whole')
parser.add_argument('--margin', type=float, default=0.05, help='the gain a candidate must beat shield by')
parser.add_argument('--last-fifth', action='store_true', help="score only each file's last fifth (the fit's held-out share)")
parser.add_argument('--threads', type=int, default=1)
args = parser.parse_args()
torch.set_num_threads(args.threads)

net = load(args.net)
for path in args.dumps:
    dump = load(path)
    obs, gain = dump['obs'], dump['gain']
    if args.last_fifth:
        start = int(0.8 * len(obs))
        obs, gain = obs[start:], gain[start:]
    with torch.no_grad():
        logits = torch.cat([chooser_logits(net, part) for part in obs.split(1 << 16)])
    print(f"{path} ({len(obs)} bodyguard-steps): ", end='')
    report_choices(logits, gain, planner_labels(gain, args.margin))
