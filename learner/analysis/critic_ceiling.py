"""How much of the Monte-Carlo return can a critic's inputs explain at all?

Fits value functions by plain regression to the discounted returns that
`learner critic-check --dump FILE` writes, and prints, for each target (the whole training
reward's return, and its threat term's), the share of the held-out return's variance that
each explains: the run's own TD-trained critic, an MLP over the flat critic's inputs
(global: the team rotated from the bodyguard, as the shared MADDPG critic reads it; local:
its own observation and action, as DDPG's), and deep sets over the observed bystanders
(`critic_architecture = "deep-sets"`, global or local context). docs/results/notes.md,
hypothesis 14, has the figures and the commands.

Run with the Python that deploy/setup.sh installs libtorch with (it has torch):
    ~/.cache/bodyguard/torch-*/bin/python learner/analysis/critic_ceiling.py TRAIN TEST
"""
import argparse, sys
import torch

from dumps import load, mlp, standardise

parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
parser.add_argument('train', help='a critic-check --dump file to fit on')
parser.add_argument('test', help='one of other episodes (another --seed) to score on')
parser.add_argument('--epochs', type=int, default=15)
parser.add_argument('--targets', default='total,threat')
parser.add_argument('--mlps', default='global,local', help='flat inputs to fit an MLP on ("" for none)')
parser.add_argument('--sets', default='global,local', help='deep-sets contexts to fit ("" for none)')
args = parser.parse_args()
torch.set_num_threads(1)
torch.manual_seed(0)

train, test = load(args.train), load(args.test)
A, O = train['obs'].shape[1], train['obs'].shape[2]
K = 10                    # observed bystanders (the paper's scenario)
CROWD = 8 + 2 * (A - 1)   # first bystander column (actor/src/world/observe.rs)


def per_bodyguard(rows):
    return torch.cat(rows, 0)


def flat_inputs(d, kind):
    def team(x, i):
        return torch.cat([x[:, (i + k) % A] for k in range(A)], 1)
    if kind == 'local':
        return per_bodyguard([torch.cat([d['obs'][:, i], d['act'][:, i]], 1) for i in range(A)])
    return per_bodyguard([torch.cat([team(d['obs'], i), team(d['act'], i)], 1) for i in range(A)])


def set_inputs(d, kind):
    """As learner/src/maddpg/crowd.rs builds them: bystander rows [n, K, 7], context [n, c]."""
    rows, contexts = [], []
    for i in range(A):
        o = d['obs'][:, i]
        crowd = o[:, CROWD:CROWD + 4 * K].reshape(-1, K, 4)
        from_vip = crowd[:, :, :2] + o[:, None, 2:4]
        rows.append(torch.cat([crowd, from_vip, from_vip.norm(dim=2, keepdim=True)], 2))
        context = [o[:, :CROWD], o[:, CROWD + 4 * K:]]
        team = [(i + r) % A for r in range(A)]
        if kind == 'global':
            context += [d['obs'][:, j, :2] for j in team[1:]] + [d['act'][:, j] for j in team]
        else:
            context.append(d['act'][:, i])
        contexts.append(torch.cat(context, 1))
    return per_bodyguard(rows), per_bodyguard(contexts)


def returns(d, which):
    g = {'threat': d['g_threat'], 'total': d['g_threat'] + d['g_own']}[which]
    return per_bodyguard([g[:, i] for i in range(A)])


def explained(prediction, g):
    return 1 - ((prediction - g) ** 2).mean().item() / g.var(unbiased=False).item()


class DeepSets(torch.nn.Module):
    def __init__(self, features, context, hidden=64):
        super().__init__()
        self.phi = torch.nn.Sequential(torch.nn.Linear(features + context, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, hidden), torch.nn.ReLU())
        self.rho = torch.nn.Sequential(torch.nn.Linear(hidden + context, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, 1))

    def forward(self, x):
        rows, context = x
        crowd = self.phi(torch.cat([rows, context[:, None, :].expand(-1, rows.shape[1], -1)], 2)).sum(1)
        return self.rho(torch.cat([crowd, context], 1))


def fit(model, x, g, x_test, g_test):
    """Adam on the squared error; the held-out share explained after the last epoch, and at
    the best epoch (the test set chooses it, so that one is optimistic)."""
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    pick = (lambda x, i: (x[0][i], x[1][i])) if isinstance(x, tuple) else (lambda x, i: x[i])
    best = -float('inf')
    for _ in range(args.epochs):
        order = torch.randperm(g.shape[0])
        for start in range(0, g.shape[0], 512):
            i = order[start:start + 512]
            loss = ((model(pick(x, i)).squeeze(1) - g[i]) ** 2).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        with torch.no_grad():
            last = explained(model(x_test).squeeze(1), g_test)
        best = max(best, last)
    return last, best


print(f"fit on {train['obs'].shape[0]} steps, scored on {test['obs'].shape[0]}, {A} bodyguards")
for which in args.targets.split(','):
    g, g_test = returns(train, which), returns(test, which)
    q = per_bodyguard([test['q'][:, i] for i in range(A)])
    if which == 'threat':  # a one-head critic's threat part is Q − G_own
        q = q - per_bodyguard([test['g_own'][:, i] for i in range(A)])
    print(f"{which:6s} the run's TD critic{'':26s} {100 * explained(q, g_test):5.1f}%")
    for kind in filter(None, args.mlps.split(',')):
        x, x_test = flat_inputs(train, kind), flat_inputs(test, kind)
        last, best = fit(mlp(x.shape[1], 64, 1), standardise(x, x), g, standardise(x_test, x), g_test)
        print(f"{which:6s} regression, {kind:6s} flat MLP 64 x 64{'':10s} {100 * last:5.1f}% (best epoch {100 * best:.1f}%)")
    for kind in filter(None, args.sets.split(',')):
        (rows, context), (rows_test, context_test) = set_inputs(train, kind), set_inputs(test, kind)
        model = DeepSets(rows.shape[2], context.shape[1])
        x = (standardise(rows, rows), standardise(context, context))
        x_test = (standardise(rows_test, rows), standardise(context_test, context))
        last, best = fit(model, x, g, x_test, g_test)
        print(f"{which:6s} regression, {kind:6s} deep sets over bystanders {100 * last:5.1f}% (best epoch {100 * best:.1f}%)")
    sys.stdout.flush()
