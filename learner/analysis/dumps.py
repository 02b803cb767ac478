"""What the analysis scripts share: reading the safetensors dumps that `learner critic-check
--dump`, `learner slope-follow --dump` and `learner planner-dump` write, and writing the
networks `learner distil-eval` reads, with torch alone (the Python of ~/.cache/bodyguard/torch-*
has no safetensors package); the regression's plain network and input scaling; and the
square's symmetries of an observation."""
import json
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
    k = (obs.shape[1] - 8 - 4 - 8 - 2) // 4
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
