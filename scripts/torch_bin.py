#!/usr/bin/env python3
"""Write a checkpoint shaped like the released Uni-World VLA's `pytorch_model.bin`.

The real format of `torch.save(state_dict)`: a zip whose `archive/data.pkl` pickles an
OrderedDict name -> tensor, each tensor `torch._utils._rebuild_tensor_v2(storage, offset, size,
stride, requires_grad, hooks)` with its storage a persistent id ('storage', torch.<Type>Storage,
key, 'cpu', numel) whose bytes are the zip entry `archive/data/<key>`. Written with the standard
library and numpy only (torch is not needed, nor on every machine).

    python3 scripts/torch_bin.py from-safetensors IN.safetensors OUT.bin [--dtype f32|f16|bf16] [--prefix P]
    python3 scripts/torch_bin.py random KEYS.json OUT.bin [--dtype ...] [--seed S]

KEYS.json is `uniworld checkpoint expected --preset uniworld_vla --json` (names and shapes); the
random mode writes real-size files tensor by tensor (each N(0, 0.02), norms 1) without holding
them all.
"""

import argparse
import collections
import io
import json
import pickle
import struct
import sys
import types
import zipfile

import numpy as np

# Stand-ins for the torch globals the pickle names; only their module and name are written.
_torch = types.ModuleType("torch")
_utils = types.ModuleType("torch._utils")
for _name in ("FloatStorage", "HalfStorage", "BFloat16Storage"):
    _cls = type(_name, (), {})
    _cls.__module__ = "torch"
    setattr(_torch, _name, _cls)


def _rebuild_tensor_v2(*args):  # never called: the reader rebuilds
    raise RuntimeError("stand-in")


_rebuild_tensor_v2.__module__ = "torch._utils"
_utils._rebuild_tensor_v2 = _rebuild_tensor_v2
_torch._utils = _utils
sys.modules["torch"] = _torch
sys.modules["torch._utils"] = _utils

STORAGE = {"f32": "FloatStorage", "f16": "HalfStorage", "bf16": "BFloat16Storage"}


class _Storage:
    def __init__(self, key, kind, numel):
        self.key, self.kind, self.numel = key, kind, numel


class _Tensor:
    """Pickles as torch's `_rebuild_tensor_v2` call over a persistent storage."""

    def __init__(self, storage, shape):
        self.storage, self.shape = storage, tuple(shape)

    def __reduce__(self):
        stride, acc = [], 1
        for d in reversed(self.shape):
            stride.append(acc)
            acc *= d
        return (_rebuild_tensor_v2, (self.storage, 0, self.shape, tuple(reversed(stride)), False, collections.OrderedDict()))


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, _Storage):
            return ("storage", getattr(_torch, STORAGE[obj.kind]), obj.key, "cpu", obj.numel)
        return None


def to_bytes(a, kind):
    """Little-endian bytes of float array `a` in `kind` (bf16: round to nearest even)."""
    a = np.ascontiguousarray(a, dtype=np.float32)
    if kind == "f32":
        return a.astype("<f4").tobytes()
    if kind == "f16":
        return a.astype("<f2").tobytes()
    bits = a.view(np.uint32)
    rounded = (bits + 0x7FFF + ((bits >> 16) & 1)) >> 16
    return rounded.astype("<u2").tobytes()


def read_safetensors(path):
    """(name, float32 array) of every tensor of a safetensors file, in file order."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        data = f.read()
    types_ = {"F32": np.float32, "F16": np.float16, "F64": np.float64}
    out = []
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        a, b = meta["data_offsets"]
        if meta["dtype"] == "BF16":
            raw = np.frombuffer(data[a:b], dtype="<u2").astype(np.uint32) << 16
            arr = raw.view(np.float32)
        else:
            arr = np.frombuffer(data[a:b], dtype=types_[meta["dtype"]]).astype(np.float32)
        out.append((name, arr.reshape(meta["shape"])))
    return out


def write_bin(out, tensors, kind, prefix=""):
    """Writes `tensors` (an iterable of (name, array)) as a PyTorch zip at `out`."""
    state = collections.OrderedDict()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as z:
        for i, (name, arr) in enumerate(tensors):
            key = str(i)
            z.writestr(f"archive/data/{key}", to_bytes(arr, kind))
            state[name] = _Tensor(_Storage(key, kind, int(arr.size)), arr.shape)
        obj = {prefix: state} if prefix else state
        buf = io.BytesIO()
        _Pickler(buf, protocol=2).dump(obj)
        z.writestr("archive/data.pkl", buf.getvalue())
        z.writestr("archive/byteorder", "little")
        z.writestr("archive/version", "3\n")


def random_tensors(keys, seed):
    rng = np.random.default_rng(seed)
    for entry in keys:
        name, shape = entry["key"], entry["shape"]
        if "norm" in name and name.endswith(".weight"):
            yield name, np.ones(shape, dtype=np.float32)
        else:
            yield name, (rng.standard_normal(shape, dtype=np.float32) * 0.02)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="mode", required=True)
    a = sub.add_parser("from-safetensors")
    a.add_argument("input")
    a.add_argument("output")
    b = sub.add_parser("random")
    b.add_argument("keys")
    b.add_argument("output")
    b.add_argument("--seed", type=int, default=0)
    for q in (a, b):
        q.add_argument("--dtype", choices=sorted(STORAGE), default="f32")
        q.add_argument("--prefix", default="", help="wrap the state dict under this key (as some trainers save it)")
    args = p.parse_args(argv)
    if args.mode == "from-safetensors":
        tensors = read_safetensors(args.input)
    else:
        with open(args.keys) as f:
            tensors = random_tensors(json.load(f), args.seed)
    write_bin(args.output, tensors, args.dtype, args.prefix)


if __name__ == "__main__":
    main()
