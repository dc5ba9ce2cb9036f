"""Write a state_dict of numpy arrays as a ``torch.save`` zip checkpoint, without torch.

The pickle is emitted opcode by opcode (protocol 2, as torch writes it) so that it refers to
``torch._utils._rebuild_tensor_v2`` and ``torch.<X>Storage`` without importing torch; both
``torch.load(path)`` and ``torch.load(path, weights_only=True)`` accept the result.
"""
from __future__ import annotations

import pickle
import struct
import zipfile
from pathlib import Path

import ml_dtypes
import numpy as np

from jaxnav.fileio import atomic_write

from .torch_reader import CheckpointError

_STORAGE_NAMES = {
    np.dtype(np.float64): "DoubleStorage",
    np.dtype(np.float32): "FloatStorage",
    np.dtype(np.float16): "HalfStorage",
    np.dtype(ml_dtypes.bfloat16): "BFloat16Storage",
    np.dtype(np.int64): "LongStorage",
    np.dtype(np.int32): "IntStorage",
    np.dtype(np.int16): "ShortStorage",
    np.dtype(np.int8): "CharStorage",
    np.dtype(np.uint8): "ByteStorage",
    np.dtype(np.bool_): "BoolStorage",
    np.dtype(np.complex64): "ComplexFloatStorage",
    np.dtype(np.complex128): "ComplexDoubleStorage",
}
_ALIGN = 64  # torch aligns storage records to 64 bytes (for mmap loading)
_ARCHIVE = "archive"


class _PickleOps:
    """Builds a protocol-2 pickle from opcodes."""

    def __init__(self):
        self.out = bytearray(pickle.PROTO + b"\x02")

    def op(self, code: bytes):
        self.out += code

    def glob(self, module: str, name: str):
        self.out += pickle.GLOBAL + f"{module}\n{name}\n".encode()

    def text(self, s: str):
        data = s.encode("utf-8")
        self.out += pickle.BINUNICODE + struct.pack("<I", len(data)) + data

    def int(self, n: int):
        if 0 <= n < 2**31:
            self.out += pickle.BININT + struct.pack("<i", n)
        else:
            data = n.to_bytes((n.bit_length() + 8) // 8, "little", signed=True)
            self.out += pickle.LONG1 + bytes([len(data)]) + data

    def tuple(self, items):
        self.op(pickle.MARK)
        for n in items:
            self.int(n)
        self.op(pickle.TUPLE)

    def empty_ordered_dict(self):
        self.glob("collections", "OrderedDict")
        self.op(pickle.EMPTY_TUPLE + pickle.REDUCE)


def _tensor(ops: _PickleOps, storage_key: str, arr: np.ndarray):
    """``_rebuild_tensor_v2(storage, 0, shape, contiguous strides, False, OrderedDict())``."""
    ops.glob("torch._utils", "_rebuild_tensor_v2")
    ops.op(pickle.MARK)
    ops.op(pickle.MARK)
    ops.text("storage")
    ops.glob("torch", _STORAGE_NAMES[arr.dtype])
    ops.text(storage_key)
    ops.text("cpu")
    ops.int(arr.size)
    ops.op(pickle.TUPLE + pickle.BINPERSID)
    ops.int(0)
    ops.tuple(arr.shape)
    ops.tuple(_contiguous_strides(arr.shape))
    ops.op(pickle.NEWFALSE)
    ops.empty_ordered_dict()
    ops.op(pickle.TUPLE + pickle.REDUCE)


def _contiguous_strides(shape) -> list[int]:
    strides, step = [], 1
    for n in reversed(shape):
        strides.append(step)
        step *= max(n, 1)
    return strides[::-1]


def _little_endian(arr: np.ndarray) -> np.ndarray:
    arr = np.asarray(arr, order="C")  # (np.ascontiguousarray would turn 0-d into 1-d)
    return arr.astype(arr.dtype.newbyteorder("<")) if arr.dtype.byteorder == ">" else arr


def _records(state_dict) -> list[tuple[str, bytes]]:
    ops = _PickleOps()
    ops.empty_ordered_dict()
    ops.op(pickle.MARK)
    storages = []
    for i, (key, value) in enumerate(state_dict.items()):
        arr = _little_endian(np.asarray(value))
        if arr.dtype not in _STORAGE_NAMES:
            raise CheckpointError(f"{key}: dtype {arr.dtype} has no torch storage type")
        ops.text(str(key))
        _tensor(ops, str(i), arr)
        storages.append((f"data/{i}", arr.tobytes()))
    ops.op(pickle.SETITEMS + pickle.STOP)
    meta = [(".format_version", b"1"), (".storage_alignment", str(_ALIGN).encode()), ("byteorder", b"little")]
    return [("data.pkl", bytes(ops.out)), *meta, *storages, ("version", b"3\n")]


def _write_aligned(zf: zipfile.ZipFile, name: str, data: bytes):
    info = zipfile.ZipInfo(f"{_ARCHIVE}/{name}", date_time=(1980, 1, 1, 0, 0, 0))
    header_end = zf.fp.tell() + 30 + len(info.filename.encode()) + 4
    pad = -header_end % _ALIGN
    info.extra = struct.pack("<HH", 0x4246, pad) + b"Z" * pad  # torch's padding field id 'FB'
    zf.writestr(info, data, compress_type=zipfile.ZIP_STORED)


def write_state_dict(state_dict, path) -> None:
    """Write ``{key: array}`` to ``path`` as a flat torch state_dict (atomically)."""
    path = Path(path)
    records = _records(state_dict)

    def write(f):
        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as zf:
            for name, data in records:
                _write_aligned(zf, name, data)

    atomic_write(path, write)
