"""What the analysis scripts share: reading the safetensors dumps that `learner critic-check
--dump`, `learner slope-follow --dump` and `learner planner-dump` write, and writing the
networks `learner distil-eval` reads, with torch alone (the Python of ~/.cache/bodyguard/torch-*
has no safetensors package); the regression's plain network and input scaling; the
square's symmetries of an observation; and, for the fits of the planner's decisions, their
common options, the states they fit, their training loop, the planner's labels and how well a
chooser's logits take them."""
import json
import math
import struct

import torch


def load(path):
    """A safetensors file of f32 tensors, as a dict of name → tensor."""
    raw = open(path, 'rb').read()
    n = struct.unpack('<Q', raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    out = {}
    for name, t in header.items():
        if name != '__metadata__':
            a, b = t['data_offsets']
            data = bytearray(raw[8 + n + a:8 + n + b])
            out[name] = torch.frombuffer(data, dtype=torch.float32).view(t['shape'])
    return out


def save(path, tensors):
    """Writes a dict of name → tensor as a safetensors file of f32 tensors."""
    header, blobs, offset = {}, [], 0
    for name, t in tensors.items():
        flat = t.detach().float().flatten().tolist()
        raw = struct.pack(f'<{len(flat)}f', *flat)
        header[name] = {'dtype': 'F32', 'shape': list(t.shape), 'data_offsets': [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    encoded = json.dumps(header).encode()
    encoded += b' ' * (-len(encoded) % 8)
    with open(path, 'wb') as f:
        f.write(struct.pack('<Q', len(encoded)) + encoded + b''.join(blobs))


def mlp(inputs, hidden, outputs):
    """Two ReLU layers of `hidden` units."""
    return torch.nn.Sequential(torch.nn.Linear(inputs, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden),
                               torch.nn.ReLU(), torch.nn.Linear(hidden, outputs))


# Where the observation's bystanders are (actor/src/world/observe.rs, 3 bodyguards, 4 symbols,
# shield's advice last): each one's position minus own and velocity, nearest the VIP first.
BYSTANDERS_AT = 12
BYSTANDER_LEN = 4


def bystander_count(obs_dim):
    """K, the observed bystanders, of an observation of `obs_dim` values (as `transformed` reads it)."""
    return (obs_dim - 8 - 4 - 8 - 2) // BYSTANDER_LEN


def context_and_crowd(x):
    """An observation's parts as a set network reads them: the context (everything but the
    bystanders: own state, the VIP, teammates, utterances, the advice) and the crowd,
    (rows, K, BYSTANDER_LEN)."""
    end = BYSTANDERS_AT + BYSTANDER_LEN * bystander_count(x.shape[1])
    context = torch.cat([x[:, :BYSTANDERS_AT], x[:, end:]], 1)
    return context, x[:, BYSTANDERS_AT:end].reshape(len(x), -1, BYSTANDER_LEN)


class SetChooser(torch.nn.Module):
    """A chooser that reads the crowd as a set (hypothesis 46): one network `phi` (two ReLU
    layers) sees each bystander with the context, its outputs are summed and maxed over the
    bystanders, and `rho` (one ReLU layer, then the logits) reads the context with both.
    The same network for every bystander learns what one at a given place means once, where
    the flat network learns it for each of the K slots of the sorted crowd.

    actor/src/policy/chooser_net.rs plays it from the tensors `set_tensors` names: phi0, phi1
    ([bystander, context] in), rho0 ([context, sum, max] in), rho1."""

    def __init__(self, obs_dim, phi_hidden, hidden, outputs):
        super().__init__()
        context = obs_dim - BYSTANDER_LEN * bystander_count(obs_dim)
        self.phi0 = torch.nn.Linear(BYSTANDER_LEN + context, phi_hidden)
        self.phi1 = torch.nn.Linear(phi_hidden, phi_hidden)
        self.rho0 = torch.nn.Linear(context + 2 * phi_hidden, hidden)
        self.rho1 = torch.nn.Linear(hidden, outputs)

    LAYERS = ('phi0', 'phi1', 'rho0', 'rho1')

    def forward(self, x):
        context, crowd = context_and_crowd(x)
        each = torch.cat([crowd, context.unsqueeze(1).expand(-1, crowd.shape[1], -1)], 2)
        each = self.phi1(self.between(self.phi0(each).relu())).relu()
        pooled = torch.cat([context, each.sum(1), each.max(1).values], 1)
        return self.rho1(self.rho0(pooled).relu())

    def between(self, each):
        """What φ1 reads of φ0's units (rows, K, units): here, the units themselves."""
        return each

    @classmethod
    def from_tensors(cls, tensors):
        """The network whose tensors `set_tensors` wrote (e.g. read back by `load`)."""
        phi_hidden, hidden, outputs = (tensors[f'{name}.weight'].shape[0] for name in ('phi0', 'rho0', 'rho1'))
        net = cls(tensors['mean'].shape[0], phi_hidden, hidden, outputs, *cls.extra_widths(tensors))
        net.load_state_dict({k: v for k, v in tensors.items() if k not in ('mean', 'std')})
        return net

    @staticmethod
    def extra_widths(tensors):
        return ()

    def set_tensors(self):
        return {f'{name}.{part}': getattr(getattr(self, name), part).detach()
                for name in self.LAYERS for part in ('weight', 'bias')}


class AttentionChooser(SetChooser):
    """A set chooser whose bystanders see one another (hypothesis 49): after φ's first layer,
    each bystander attends over the row's bystanders (scaled dot-product scores of `att_q`
    and `att_k`, one head) and φ's second layer reads its own units beside the attended mean
    of everyone's. Sum and max pooling alone let `rho` see the crowd only after each
    bystander was read on its own; with attention, "this one is behind that one" can shape
    what each bystander contributes."""

    def __init__(self, obs_dim, phi_hidden, hidden, outputs, key_len=32):
        super().__init__(obs_dim, phi_hidden, hidden, outputs)
        self.att_q = torch.nn.Linear(phi_hidden, key_len)
        self.att_k = torch.nn.Linear(phi_hidden, key_len)
        self.phi1 = torch.nn.Linear(2 * phi_hidden, phi_hidden)

    LAYERS = ('phi0', 'att_q', 'att_k', 'phi1', 'rho0', 'rho1')

    def between(self, each):
        """Each bystander's units beside the mean of its row's, weighted by its attention."""
        scores = self.att_q(each) @ self.att_k(each).transpose(1, 2) / math.sqrt(self.att_q.out_features)
        return torch.cat([each, scores.softmax(2) @ each], 2)

    @staticmethod
    def extra_widths(tensors):
        return (tensors['att_q.weight'].shape[0],)


def crowd_shared_standardisation(x):
    """Per-feature mean and spread of `x`, with each bystander feature's pooled over the K
    slots: a set network's `phi` must see a bystander at a given place the same whichever slot
    of the sorted crowd it sits in."""
    mean, std = x.mean(0), x.std(0)
    k = bystander_count(x.shape[1])
    end = BYSTANDERS_AT + BYSTANDER_LEN * k
    crowd = x[:, BYSTANDERS_AT:end].reshape(-1, BYSTANDER_LEN)
    mean[BYSTANDERS_AT:end] = crowd.mean(0).repeat(k)
    std[BYSTANDERS_AT:end] = crowd.std(0).repeat(k)
    return mean, std + 1e-6


def train(net, rows, loss_of, epochs, batch, what='loss'):
    """Fits `net` by Adam (learning rate 2e-3, weight decay 1e-4) on a cosine schedule, over
    `epochs` passes of `rows` rows in random batches of `batch`; `loss_of(indices)` is a
    batch's loss. Prints each pass's mean loss."""
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, epochs * math.ceil(rows / batch))
    for epoch in range(epochs):
        total = 0.0
        for indices in torch.randperm(rows).split(batch):
            loss = loss_of(indices)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item() * len(indices)
        print(f"epoch {epoch + 1}/{epochs}: {what} {total / rows:.5f}", flush=True)


def standardise(x, like):
    """`x` scaled to zero mean and unit spread per feature (the last dimension), as `like` has them."""
    dims = tuple(range(like.dim() - 1))
    return (x - like.mean(dims)) / (like.std(dims) + 1e-6)


# actor/src/policy/planner.rs's CANDIDATES, in order.
CANDIDATES = torch.tensor([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0],
                           [0.5, 0.5], [0.5, -0.5], [-0.5, 0.5], [-0.5, -0.5]])

# The square's eight symmetries (rotations by quarter turns, and reflections), as matrices.
SQUARE = [torch.tensor(m, dtype=torch.float32) for m in
          ([[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]],
           [[1, 0], [0, -1]], [[-1, 0], [0, 1]], [[0, 1], [1, 0]], [[0, -1], [-1, 0]])]


def transformed(obs, g):
    """Observations under the symmetry `g`.

    The observation is relative and unrotated (actor/src/world/observe.rs), so a symmetry
    moves every vector in it and leaves the utterances be. Layout: 3 bodyguards, 4 symbols,
    shield's advice last, K bystanders."""
    k = bystander_count(obs.shape[1])
    vectors = [0, 2, 4, 6, 8, 10] + [12 + 2 * i for i in range(2 * k)] + [obs.shape[1] - 2]
    x = obs.clone()
    for c in vectors:
        x[:, c:c + 2] = obs[:, c:c + 2] @ g.T
    return x


def candidate_image(g):
    """Where `g` takes each candidate: `image[k]` is the index of g · CANDIDATES[k]."""
    moved = CANDIDATES @ g.T
    return torch.tensor([int(((CANDIDATES - m).abs().sum(1) < 1e-6).nonzero()) for m in moved])


def symmetric(obs, label, fixed=0):
    """`obs` and `label` under each of the square's symmetries, stacked. Classes below `fixed`
    stay as they are (e.g. "keep shield's movement"); class `fixed + k` is candidate k, which
    each symmetry moves."""
    pairs = []
    for g in SQUARE:
        image = torch.cat([torch.arange(fixed), fixed + candidate_image(g)])
        pairs.append((transformed(obs, g), image[label]))
    return torch.cat([x for x, _ in pairs]), torch.cat([y for _, y in pairs])


def fit_arguments(parser):
    """Adds the options every fit of the planner's decisions takes to `parser`."""
    parser.add_argument('dumps', nargs='+', help="planner-dump files (planner.safetensors); each one's last fifth is held out")
    parser.add_argument('--out', required=True, help='where the network goes (safetensors)')
    parser.add_argument('--margin', type=float, default=0.05, help='the gain a candidate must beat shield by')
    parser.add_argument('--keep-share', type=float, default=0.15,
                        help="the share of the states where the planner keeps shield's movement that is fitted")
    parser.add_argument('--epochs', type=int, default=4)
    parser.add_argument('--batch', type=int, default=1024)
    parser.add_argument('--hidden', type=int, default=256)
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--seed', type=int, default=0, help="the fit's random seed (the kept states, the order, the start)")


def parse_fit_arguments(parser):
    """`parser`'s arguments, checked, with torch's threads and seed set from them."""
    args = parser.parse_args()
    if not 0 < args.keep_share <= 1:
        parser.error('--keep-share must be in (0, 1]')
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    return args


def planner_states(paths, margin, keep_share):
    """The planner dumps at `paths`, concatenated, as the fits take them: `obs`, `gain`,
    `held_out` (each file's last fifth, whole episodes the fit never sees), `label`
    (planner_labels) and `fitted` (the states fitted: every departure outside the held-out
    fifths, and `keep_share` of the states where the planner keeps shield's movement, drawn
    from torch's generator)."""
    dumps = [load(path) for path in paths]
    obs, gain = torch.cat([d['obs'] for d in dumps]), torch.cat([d['gain'] for d in dumps])
    held_out = torch.cat([torch.arange(len(d['obs'])) >= int(0.8 * len(d['obs'])) for d in dumps])
    del dumps  # a tripled dump's rows are gigabytes; the fitted copies need the room
    label = planner_labels(gain, margin)
    keep = torch.rand(len(obs)) < keep_share
    return obs, gain, held_out, label, ~held_out & ((label > 0) | keep)


def planner_labels(gain, margin):
    """The planner's choice in each state: 1 + the best candidate where it gains more than
    `margin` on shield's movement, else 0 (keep shield's)."""
    best_gain, best = gain.max(1)
    return torch.where(best_gain > margin, best + 1, torch.zeros_like(best))


def report_choices(logits, gain, label, thresholds=(0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)):
    """Prints how a chooser's logits (index 0: shield's movement, then CANDIDATES) do on these
    states: how often the planner leaves shield and what that gains a decision, how often the
    chooser's candidate is the planner's where it does, and what leaving at each threshold of
    P(leave) gains. Acting leaves shield's movement where the network puts more than the
    threshold on leaving, for the candidate it rates highest (an argmax over all ten would
    almost never leave)."""
    g = torch.cat([torch.zeros(len(gain), 1), gain], 1).double()
    departs = label > 0
    planner = torch.where(departs, g.max(1).values, torch.zeros(len(g), dtype=g.dtype))
    leave = 1 - logits.softmax(1)[:, 0]
    candidate = 1 + logits[:, 1:].argmax(1)
    print(f"the planner leaves on {100 * departs.double().mean():.1f}% and gains {planner.mean():.4f} a "
          f"decision; the network's candidate is the planner's on {100 * (candidate == label)[departs].double().mean():.1f}% "
          f"of those")
    for threshold in thresholds:
        choice = torch.where(leave > threshold, candidate, torch.zeros_like(candidate))
        realised = g.gather(1, choice.unsqueeze(1)).squeeze(1)
        print(f"    leaving where P(leave) > {threshold}: on {100 * (choice > 0).double().mean():.1f}%, "
              f"gains {realised.mean():.4f} a decision")


def chooser_tensors(net, mean, std):
    """What `distilled:NET` reads of a fitted chooser (a flat `mlp` or a `SetChooser`) and
    the standardisation its rows were fitted under, by name."""
    tensors = {'mean': mean, 'std': std}
    if isinstance(net, SetChooser):
        tensors.update(net.set_tensors())
    else:
        for i, layer in enumerate(l for l in net if isinstance(l, torch.nn.Linear)):
            tensors[f'l{i}.weight'] = layer.weight.detach()
            tensors[f'l{i}.bias'] = layer.bias.detach()
    return tensors


def chooser_logits(net, obs):
    """The logits of a network planner_distil.py wrote (a dict of its tensors) on `obs`."""
    x = (obs - net['mean']) / net['std']
    if 'phi0.weight' in net:
        with torch.no_grad():
            return (AttentionChooser if 'att_q.weight' in net else SetChooser).from_tensors(net)(x)
    # l0, l1, … in the order the Rust loader reads them (by number: 'l10' after 'l9').
    layers = sorted({k.split('.')[0] for k in net if k.startswith('l')}, key=lambda name: int(name[1:]))
    for i, name in enumerate(layers):
        x = x @ net[f'{name}.weight'].T + net[f'{name}.bias']
        if i + 1 < len(layers):
            x = x.clamp_min(0)
    return x
