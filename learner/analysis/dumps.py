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
import time

import torch


def load(path):
    """A safetensors file of f32 tensors, as a dict of name → tensor, each read straight into
    its own buffer (reading the file whole first would need the room twice)."""
    start, header = read_header(path)
    out = {}
    with open(path, 'rb') as f:
        for name, t in header.items():
            if name != '__metadata__':
                a, b = t['data_offsets']
                data = bytearray(b - a)
                read_into(f, start + a, memoryview(data), f"{path}: {name}")
                out[name] = torch.frombuffer(data, dtype=torch.float32).view(t['shape'])
    return out


def read_into(f, offset, view, what):
    """Fills `view` from the open file `f` at `offset`; one read may return less than asked
    (about 2 GB at most on Linux)."""
    f.seek(offset)
    while view:
        got = f.readinto(view)
        if not got:
            raise ValueError(f"{what} ends early")
        view = view[got:]


def read_header(path):
    """A safetensors file's header (name → dtype, shape, data offsets) and where its data starts."""
    with open(path, 'rb') as f:
        length = struct.unpack('<Q', f.read(8))[0]
        return 8 + length, json.loads(f.read(length))


def load_stacked(paths, names):
    """Each of the tensors `names` of the safetensors files at `paths`, concatenated over the
    files along its first dimension, as a dict of name → tensor. Read straight into place:
    loading each file and then concatenating needs the room twice, and the planner's dumps are
    gigabytes (docs/results/notes.md, after hypothesis 50: 450,000 episodes of them, 9 GB,
    peak at 20.4 GB in planner_distil.py this way)."""
    headers = [read_header(path) for path in paths]
    out = {}
    for name in names:
        shapes = [header[name]['shape'] for _, header in headers]
        if any(header[name]['dtype'] != 'F32' for _, header in headers):
            raise ValueError(f"{name}: not f32 in every file")
        if any(shape[1:] != shapes[0][1:] for shape in shapes):
            raise ValueError(f"{name}: the files' shapes {shapes} differ past the first dimension")
        rows, row_len = sum(shape[0] for shape in shapes), math.prod(shapes[0][1:])
        data = bytearray(4 * rows * row_len)
        at = 0
        for path, (start, header) in zip(paths, headers):
            a, b = header[name]['data_offsets']
            with open(path, 'rb') as f:
                read_into(f, start + a, memoryview(data)[at:at + b - a], f"{path}: {name}")
            at += b - a
        out[name] = torch.frombuffer(data, dtype=torch.float32).view(rows, *shapes[0][1:])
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
# shield's advice last): each one's position minus own and velocity, nearest the VIP first
# (the dumps' scenarios keep [scenario.observation] nearest_to at its default).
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
        each = self.each_bystander(self.phi0(each).relu())
        pooled = torch.cat([context, each.sum(1), each.max(1).values], 1)
        return self.rho1(self.rho0(pooled).relu())

    def each_bystander(self, each):
        """φ's layers after the first, on its units (rows, K, units)."""
        return self.phi1(each).relu()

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
    and `att_k`, one set of `key_len` rows of each per head) and φ's second layer reads its
    own units beside each head's attended mean of everyone's. Sum and max pooling alone let
    `rho` see the crowd only after each bystander was read on its own; with attention, "this
    one is behind that one" can shape what each bystander contributes. More heads (hypothesis
    50) let it weigh the others by more than one such relation at once, and more layers
    (hypothesis 53) let what a bystander contributes depend on what the others made of theirs:
    layer 2 attends over φ1's units (`att2_q`, `att2_k`) and `phi2` reads them, and so on."""

    def __init__(self, obs_dim, phi_hidden, hidden, outputs, key_len=32, heads=1, layers=1):
        super().__init__(obs_dim, phi_hidden, hidden, outputs)
        self.heads, self.layers = heads, layers
        names = ['phi0']
        for layer in range(1, layers + 1):
            prefix = attention_prefix(layer)
            setattr(self, f'{prefix}_q', torch.nn.Linear(phi_hidden, heads * key_len))
            setattr(self, f'{prefix}_k', torch.nn.Linear(phi_hidden, heads * key_len))
            setattr(self, f'phi{layer}', torch.nn.Linear((1 + heads) * phi_hidden, phi_hidden))
            names += [f'{prefix}_q', f'{prefix}_k', f'phi{layer}']
        self.LAYERS = tuple(names) + ('rho0', 'rho1')

    def each_bystander(self, each):
        for layer in range(1, self.layers + 1):
            each = getattr(self, f'phi{layer}')(self.between(each, attention_prefix(layer))).relu()
        return each

    def between(self, each, prefix):
        """Each bystander's units beside the mean of its row's, weighted by each head's attention
        of the layer whose queries and keys are `{prefix}_q` and `{prefix}_k` (rows, K,
        (1 + heads) * units)."""
        att_q, att_k = getattr(self, f'{prefix}_q'), getattr(self, f'{prefix}_k')
        key_len = att_q.out_features // self.heads
        queries, keys = att_q(each), att_k(each)
        mixed = [each]
        for head in range(self.heads):
            part = slice(head * key_len, (head + 1) * key_len)
            scores = queries[..., part] @ keys[..., part].transpose(1, 2) / math.sqrt(key_len)
            mixed.append(scores.softmax(2) @ each)
        return torch.cat(mixed, 2)

    @staticmethod
    def extra_widths(tensors):
        """(key_len, heads, layers): φ1 reads (1 + heads) blocks of φ0's units."""
        heads = tensors['phi1.weight'].shape[1] // tensors['phi0.weight'].shape[0] - 1
        layers = 1
        while f'phi{layers + 1}.weight' in tensors:
            layers += 1
        return (tensors['att_q.weight'].shape[0] // heads, heads, layers)


def attention_prefix(layer):
    """The name of attention layer `layer`'s queries and keys: `att` for the first (the name
    the committed classifier was written with), `att2`, `att3`, … after it."""
    return 'att' if layer == 1 else f'att{layer}'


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
    batch's loss. Prints each pass's mean loss, and a `Progress` line a minute within it."""
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, epochs * math.ceil(rows / batch))
    progress = Progress(epochs * rows)
    for epoch in range(epochs):
        total, seen = 0.0, 0
        for indices in torch.randperm(rows).split(batch):
            loss = loss_of(indices)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item() * len(indices)
            seen += len(indices)
            progress.advance(len(indices), f"epoch {epoch + 1}/{epochs}: {what} so far {total / seen:.5f}")
        print(f"epoch {epoch + 1}/{epochs}: {what} {total / rows:.5f}", flush=True)


class Progress:
    """A line every `every` seconds with how far a long fit is, its rate and the time left:
    an epoch over the four dumps takes a quarter of an hour on two threads."""

    def __init__(self, rows, every=60.0):
        self.rows, self.every, self.done = rows, every, 0
        self.start = self.last = time.monotonic()

    def advance(self, rows, what):
        self.done += rows
        now = time.monotonic()
        if now - self.last < self.every:
            return
        self.last = now
        rate = self.done / (now - self.start)
        minutes, seconds = divmod(round((self.rows - self.done) / rate), 60)
        print(f"  {what}; {100 * self.done / self.rows:.0f}% of the fit, {rate:,.0f} rows/s, "
              f"{minutes} min {seconds:02} s left", flush=True)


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


def transformed(obs, g, out=None):
    """Observations under the symmetry `g` (written into `out` where given).

    The observation is relative and unrotated (actor/src/world/observe.rs), so a symmetry
    moves every vector in it and leaves the utterances be. Layout: 3 bodyguards, 4 symbols,
    shield's advice last, K bystanders."""
    k = bystander_count(obs.shape[1])
    vectors = [0, 2, 4, 6, 8, 10] + [12 + 2 * i for i in range(2 * k)] + [obs.shape[1] - 2]
    x = obs.clone() if out is None else out.copy_(obs)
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
    labels = []
    for g in SQUARE:
        image = torch.cat([torch.arange(fixed), fixed + candidate_image(g)])
        labels.append(image[label])
    return images(obs), torch.cat(labels)


def images(obs):
    """`obs` under each of the square's symmetries, stacked in SQUARE's order, each written
    into its place: stacking copies would need the room twice."""
    out = torch.empty(len(SQUARE) * len(obs), obs.shape[1])
    for g, part in zip(SQUARE, out.split(len(obs))):
        transformed(obs, g, out=part)
    return out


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
    dumps = load_stacked(paths, ('obs', 'gain'))
    obs, gain = dumps['obs'], dumps['gain']
    held_out = torch.cat([torch.arange(rows) >= int(0.8 * rows) for rows in dump_rows(paths)])
    label = planner_labels(gain, margin)
    keep = torch.rand(len(obs)) < keep_share
    return obs, gain, held_out, label, ~held_out & ((label > 0) | keep)


def dump_rows(paths):
    """The bodyguard-steps in each planner dump at `paths`, from its header alone."""
    return [read_header(path)[1]['obs']['shape'][0] for path in paths]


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
