"""Read ``torch.save`` zip checkpoints into numpy, without torch and without running pickled code.

The pickle inside a checkpoint is loaded by an unpickler that resolves only the globals a
state_dict needs (tensor rebuild functions, storage types, dtypes, ``OrderedDict`` and a few
builtins); any other global is refused before it can be called.
"""
from __future__ import annotations

import collections
import io
import math
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import ml_dtypes
import numpy as np


class CheckpointError(Exception):
    """A checkpoint that cannot be read, is unsafe, or does not match the expected layout."""


# torch storage class / dtype name -> numpy dtype
_STORAGE_DTYPES = {
    "DoubleStorage": np.float64,
    "FloatStorage": np.float32,
    "HalfStorage": np.float16,
    "BFloat16Storage": ml_dtypes.bfloat16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
    "ComplexFloatStorage": np.complex64,
    "ComplexDoubleStorage": np.complex128,
}
_TORCH_DTYPES = {
    "float64": np.float64,
    "float32": np.float32,
    "float16": np.float16,
    "bfloat16": ml_dtypes.bfloat16,
    "int64": np.int64,
    "int32": np.int32,
    "int16": np.int16,
    "int8": np.int8,
    "uint64": np.uint64,
    "uint32": np.uint32,
    "uint16": np.uint16,
    "uint8": np.uint8,
    "bool": np.bool_,
    "complex64": np.complex64,
    "complex128": np.complex128,
    "float8_e4m3fn": ml_dtypes.float8_e4m3fn,
    "float8_e5m2": ml_dtypes.float8_e5m2,
}
_LEGACY_MAGIC = b"\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19"


class _StorageType(NamedTuple):
    dtype: type | None  # None: an UntypedStorage (bytes), typed by _rebuild_tensor_v3


class _Storage(NamedTuple):
    key: str
    dtype: type | None


class _Tensor(NamedTuple):
    """A tensor reference; materialised from the archive after unpickling."""

    storage: _Storage
    offset: int
    size: tuple
    stride: tuple
    dtype: type | None


_KNOWN_DTYPES = {*_STORAGE_DTYPES.values(), *_TORCH_DTYPES.values()}


def _tensor_ref(storage, offset, size, stride, dtype) -> _Tensor:
    if not isinstance(storage, _Storage):
        raise CheckpointError(f"refused: tensor rebuilt from a {type(storage).__name__}, not a storage")
    if dtype is not None and dtype not in _KNOWN_DTYPES:
        raise CheckpointError(f"refused: tensor of dtype {dtype!r}")
    return _Tensor(storage, int(offset), tuple(map(int, size)), tuple(map(int, stride)), dtype)


def _rebuild_tensor_v2(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
    return _tensor_ref(storage, offset, size, stride, storage.dtype if isinstance(storage, _Storage) else None)


def _rebuild_tensor_v3(storage, offset, size, stride, requires_grad, hooks, dtype, metadata=None):
    return _tensor_ref(storage, offset, size, stride, dtype)


def _rebuild_parameter(data, requires_grad=False, hooks=None, state=None):
    return data


def _latin1_bytes(text, encoding="latin1"):
    if encoding != "latin1":
        raise CheckpointError(f"refused: checkpoint calls _codecs.encode with encoding {encoding!r}")
    return text.encode("latin1")


def _bytearray(*args):
    if args and not isinstance(args[0], (bytes, str)):  # bytearray(n) would allocate what the file asks for
        raise CheckpointError(f"refused: checkpoint calls bytearray({type(args[0]).__name__})")
    return bytearray(*args)


def _allowed_globals() -> dict:
    builtins = {"set": set, "frozenset": frozenset, "bytearray": _bytearray, "complex": complex}
    # protocol-2 pickles name the builtins module __builtin__
    allowed = {(m, n): b for n, b in builtins.items() for m in ("builtins", "__builtin__")}
    allowed |= {
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("_codecs", "encode"): _latin1_bytes,
        ("torch", "device"): str,
        ("torch", "Size"): tuple,
        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
        ("torch._utils", "_rebuild_tensor_v3"): _rebuild_tensor_v3,
        ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
        ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
        ("torch.storage", "UntypedStorage"): _StorageType(None),
        ("torch", "UntypedStorage"): _StorageType(None),
    }
    allowed |= {("torch", n): _StorageType(d) for n, d in _STORAGE_DTYPES.items()}
    allowed |= {("torch", n): d for n, d in _TORCH_DTYPES.items()}
    return allowed


_ALLOWED = _allowed_globals()


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise CheckpointError(f"refused: checkpoint tries to load {module}.{name}") from None

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise CheckpointError(f"refused: unknown persistent record {str(pid)[:80]}")
        _, storage_type, key, _location, _numel = pid
        if not isinstance(storage_type, _StorageType):
            raise CheckpointError(f"refused: persistent record with storage type {storage_type!r}")
        return _Storage(str(key), storage_type.dtype)


def _unpickle(data: bytes):
    try:
        return _RestrictedUnpickler(io.BytesIO(data)).load()
    except CheckpointError:
        raise
    except Exception as e:
        raise CheckpointError(f"malformed data.pkl: {type(e).__name__}: {e}") from None


def _byteswap(arr: np.ndarray) -> np.ndarray:
    unit = arr.itemsize // 2 if np.issubdtype(arr.dtype, np.complexfloating) else arr.itemsize
    return arr if unit == 1 else arr.view(f"u{unit}").byteswap().view(arr.dtype)


def _materialise(t: _Tensor, raw: bytes, big_endian: bool) -> np.ndarray:
    if t.dtype is None:
        raise CheckpointError(f"storage {t.storage.key} has no dtype")
    if min(t.size, default=0) < 0:
        raise CheckpointError(f"storage {t.storage.key}: negative tensor size {t.size}")
    if 0 in t.size:
        return np.zeros(t.size, t.dtype)
    itemsize = np.dtype(t.dtype).itemsize
    extent = t.offset + sum((n - 1) * s for n, s in zip(t.size, t.stride)) + 1
    if len(raw) % itemsize or t.offset < 0 or min(t.stride, default=0) < 0 or extent * itemsize > len(raw):
        raise CheckpointError(f"storage {t.storage.key} does not hold a tensor of shape {t.size}")
    if math.prod(t.size) * itemsize > len(raw):  # overlapping strides (an expanded view): never a weight
        raise CheckpointError(f"storage {t.storage.key}: a tensor of shape {t.size} with strides {t.stride} "
                              f"overlaps itself ({len(raw)} bytes stored)")
    flat = np.frombuffer(raw, dtype=t.dtype)
    view = np.lib.stride_tricks.as_strided(
        flat[t.offset :], shape=t.size, strides=[s * itemsize for s in t.stride], writeable=False
    )
    arr = np.array(view)
    return _byteswap(arr) if big_endian else arr


def _is_tensor_dict(obj) -> bool:
    return isinstance(obj, Mapping) and bool(obj) and all(isinstance(v, _Tensor) for v in obj.values())


def _select_state_dict(obj, key: str | None) -> Mapping:
    if key is not None:
        if not (isinstance(obj, Mapping) and _is_tensor_dict(obj.get(key))):
            raise CheckpointError(f"checkpoint has no state_dict under key {key!r}")
        return obj[key]
    if _is_tensor_dict(obj):
        return obj
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"checkpoint holds a {type(obj).__name__}, not a state_dict")
    found = [k for k, v in obj.items() if _is_tensor_dict(v)]
    if "state_dict" in found:
        return obj["state_dict"]
    if len(found) == 1:
        return obj[found[0]]
    if not found:
        raise CheckpointError(f"no state_dict in checkpoint (top-level keys: {sorted(map(str, obj))[:10]})")
    raise CheckpointError(f"ambiguous checkpoint: state_dicts under keys {found}; pick one with key=")


def _strip_module(keys) -> dict:
    out = {}
    for k in keys:
        name = str(k)
        while name.startswith("module."):
            name = name[len("module.") :]
        if name in out:
            raise CheckpointError(f"keys {out[name]!r} and {k!r} collide after stripping 'module.'")
        out[name] = k
    return out


def _open_zip(path: Path) -> zipfile.ZipFile:
    try:
        with open(path, "rb") as f:
            head = f.read(len(_LEGACY_MAGIC))
        return zipfile.ZipFile(path)
    except OSError as e:
        raise CheckpointError(f"cannot read {path}: {e.strerror or e}") from None
    except (ValueError, RuntimeError, NotImplementedError, UnicodeDecodeError) as e:  # mangled zip metadata
        raise CheckpointError(f"{path}: corrupt zip archive ({type(e).__name__}: {e})") from None
    except zipfile.BadZipFile:
        if head.startswith(_LEGACY_MAGIC):
            raise CheckpointError(
                f"{path}: legacy (non-zip) torch.save format is not supported; re-save it with torch >= 1.6"
            ) from None
        if head.startswith(b"PK"):
            raise CheckpointError(f"{path}: truncated or corrupt zip archive") from None
        if head.startswith(b"\x80"):
            raise CheckpointError(f"{path}: a plain pickle, not a torch zip checkpoint; refused to unpickle") from None
        raise CheckpointError(f"{path}: not a torch checkpoint (not a zip archive)") from None


def _archive_prefix(zf: zipfile.ZipFile, path: Path) -> str:
    pkls = sorted((n for n in zf.namelist() if n.endswith("data.pkl") and n.count("/") <= 1), key=len)
    if not pkls:
        raise CheckpointError(f"{path}: zip archive without data.pkl, not a torch checkpoint")
    return pkls[0][: -len("data.pkl")]


def _read_record(zf: zipfile.ZipFile, name: str, path: Path) -> bytes:
    try:
        return zf.read(name)
    except KeyError:
        raise CheckpointError(f"{path}: missing record {name}") from None
    except Exception as e:  # BadZipFile, zlib.error, encrypted or unsupported compression, ...
        raise CheckpointError(f"{path}: corrupt record {name}: {type(e).__name__}: {e}") from None


def read_state_dict(path, key: str | None = None) -> dict[str, np.ndarray]:
    """Read a torch zip checkpoint as ``{torch key: numpy array}``, in file order.

    Accepts a flat state_dict, ``{"state_dict": sd}`` or a mapping holding exactly one
    state_dict (``{"model": sd, "epoch": 3}``); ``key`` picks one explicitly. Leading
    ``module.`` prefixes are stripped. Raises CheckpointError on unsafe or unreadable files.
    """
    path = Path(path)
    with _open_zip(path) as zf:
        prefix = _archive_prefix(zf, path)
        sd = _select_state_dict(_unpickle(_read_record(zf, prefix + "data.pkl", path)), key)
        names = set(zf.namelist())
        big_endian = prefix + "byteorder" in names and _read_record(zf, prefix + "byteorder", path).strip() == b"big"
        raws: dict[str, bytes] = {}
        out = {}
        for name, k in _strip_module(sd).items():
            t = sd[k]
            if t.storage.key not in raws:
                raws[t.storage.key] = _read_record(zf, f"{prefix}data/{t.storage.key}", path)
            out[name] = _materialise(t, raws[t.storage.key], big_endian)
    return out
