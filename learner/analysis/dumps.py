"""Reading the safetensors dumps that `learner critic-check --dump` and `learner slope-follow
--dump` write, with torch alone (the Python of ~/.cache/bodyguard/torch-* has no safetensors
package)."""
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
