"""Writes a PyTorch-format checkpoint (torch.save zip, pickle protocol 2) without torch.

Used by the `convert` test: the tensors of a safetensors file are re-saved as a .pth the way
torch.save lays it out (archive/data.pkl with torch._utils._rebuild_tensor_v2 reductions and
persistent storage ids, archive/data/<key> raw little-endian storages), so candle's unpickler
reads it exactly as it reads a real checkpoint. Standard library only.

usage: make_pth.py IN.safetensors OUT.pth PREFIX [--nest KEY] [--extra NAME]
"""
import collections, json, pickle, struct, sys, types, zipfile

src, out, prefix = sys.argv[1], sys.argv[2], sys.argv[3]
nest = sys.argv[sys.argv.index("--nest") + 1] if "--nest" in sys.argv else None
extra = sys.argv[sys.argv.index("--extra") + 1] if "--extra" in sys.argv else None

torch = types.ModuleType("torch")
utils = types.ModuleType("torch._utils")
sys.modules["torch"], sys.modules["torch._utils"] = torch, utils


class FloatStorage:
    pass


FloatStorage.__module__ = "torch"
torch.FloatStorage = FloatStorage


def _rebuild_tensor_v2(*args):
    raise RuntimeError("only for pickling")


_rebuild_tensor_v2.__module__ = "torch._utils"
utils._rebuild_tensor_v2 = _rebuild_tensor_v2


class Storage:
    def __init__(self, key, numel):
        self.key, self.numel = key, numel


class Tensor:
    def __init__(self, storage, shape):
        self.storage, self.shape = storage, tuple(shape)

    def __reduce__(self):
        stride, acc = [], 1
        for d in reversed(self.shape):
            stride.insert(0, acc)
            acc *= d
        return (_rebuild_tensor_v2, (self.storage, 0, self.shape, tuple(stride), False, collections.OrderedDict()))


class Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            return ("storage", FloatStorage, obj.key, "cpu", obj.numel)
        return None


with open(src, "rb") as f:
    n = struct.unpack("<Q", f.read(8))[0]
    header = json.loads(f.read(n))
    body = f.read()
state, blobs = collections.OrderedDict(), {}
for i, (name, info) in enumerate(sorted((k, v) for k, v in header.items() if k != "__metadata__")):
    if not name.startswith(prefix) or info["dtype"] != "F32":
        continue
    a, b = info["data_offsets"]
    numel = (b - a) // 4
    key = str(len(blobs))
    blobs[key] = body[a:b]
    state[name[len(prefix):]] = Tensor(Storage(key, numel), info["shape"])
if extra:
    blobs[str(len(blobs))] = struct.pack("<3f", 1, 2, 3)
    state[extra] = Tensor(Storage(str(len(blobs) - 1), 3), [3])
obj = {nest: state} if nest else state
import io
buf = io.BytesIO()
Pickler(buf, protocol=2).dump(obj)
with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
    z.writestr("archive/data.pkl", buf.getvalue())
    z.writestr("archive/byteorder", "little")
    z.writestr("archive/version", "3\n")
    for k, v in blobs.items():
        z.writestr(f"archive/data/{k}", v)
