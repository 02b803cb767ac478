"""What the analysis scripts share: reading the safetensors dumps that `learner critic-check
--dump`, `learner slope-follow --dump` and `learner planner-dump` write, with torch alone (the
Python of ~/.cache/bodyguard/torch-* has no safetensors package), and the regression's plain
network and input scaling."""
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


def mlp(inputs, hidden, outputs):
    """Two ReLU layers of `hidden` units."""
    return torch.nn.Sequential(torch.nn.Linear(inputs, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden),
                               torch.nn.ReLU(), torch.nn.Linear(hidden, outputs))


def standardise(x, like):
    """`x` scaled to zero mean and unit spread per feature (the last dimension), as `like` has them."""
    dims = tuple(range(like.dim() - 1))
    return (x - like.mean(dims)) / (like.std(dims) + 1e-6)
