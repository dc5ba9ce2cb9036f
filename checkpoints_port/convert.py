"""Convert NavDP torch checkpoints to Flax params (an orbax checkpoint) and back.

A converted directory holds ``params/`` (orbax StandardCheckpointer, the bare Flax param
tree), ``extras.npz`` (torch-keyed arrays that are no Flax params, e.g. ``decoder_layer.*``)
and ``config.json`` (``jaxnav.config.to_dict``), written last: its presence marks a
complete conversion.
"""
from __future__ import annotations

import json
from pathlib import Path

import ml_dtypes
import numpy as np

from jaxnav.config import PolicyConfig, policy_from_dict, to_dict
from jaxnav.fileio import atomic_write

from .mapping import check_state_dict, check_values, expected_torch_shapes, flax_to_torch, infer_config, torch_to_flax
from .torch_reader import CheckpointError, read_state_dict
from .torch_writer import write_state_dict

CONFIG = "config.json"
PARAMS = "params"
EXTRAS = "extras.npz"
_DTYPES_KEY = "__dtypes__"  # extras.npz: json {key: dtype name} for dtypes npz cannot store (bfloat16)




def _save_extras(path: Path, extras: dict) -> None:
    arrays, dtypes = {}, {}
    for key, value in extras.items():
        arr = np.asarray(value)
        if arr.dtype.kind == "V" and hasattr(ml_dtypes, arr.dtype.name):
            dtypes[key] = arr.dtype.name
            arr = arr.view(f"u{arr.itemsize}")
        arrays[key] = arr
    arrays[_DTYPES_KEY] = np.array(json.dumps(dtypes))
    atomic_write(path, lambda f: np.savez(f, **arrays))


def _load_extras(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    dtypes = json.loads(str(arrays.pop(_DTYPES_KEY)))
    return {k: v.view(getattr(ml_dtypes, dtypes[k])) if k in dtypes else v for k, v in arrays.items()}


def _checkpointer():
    import orbax.checkpoint as ocp

    return ocp.StandardCheckpointer()


def save_converted(out_dir, cfg: PolicyConfig, params: dict, extras: dict | None = None, overwrite: bool = False):
    """Write a converted directory (see the module docstring)."""
    out = Path(out_dir).absolute()
    if (out / CONFIG).exists() and not overwrite:
        raise CheckpointError(f"{out} already holds a converted checkpoint (pass overwrite=True)")
    out.mkdir(parents=True, exist_ok=True)
    (out / CONFIG).unlink(missing_ok=True)
    ckptr = _checkpointer()
    ckptr.save(out / PARAMS, params, force=True)  # orbax writes a tmp dir, then renames it
    ckptr.wait_until_finished()
    ckptr.close()
    _save_extras(out / EXTRAS, extras or {})
    atomic_write(out / CONFIG, lambda f: f.write(json.dumps(to_dict(cfg), indent=2).encode()))


def load_converted(path) -> tuple[PolicyConfig, dict, dict]:
    """A converted directory -> ``(cfg, params, extras)``; params as numpy arrays."""
    root = Path(path).absolute()
    if not (root / CONFIG).is_file():
        raise CheckpointError(f"{root}: no {CONFIG}, not a (complete) converted checkpoint")
    cfg = policy_from_dict(json.loads((root / CONFIG).read_text()))
    ckptr = _checkpointer()
    try:
        params = ckptr.restore(root / PARAMS)
    except Exception as e:  # orbax raises assorted types for missing / damaged checkpoints
        raise CheckpointError(f"{root / PARAMS}: cannot restore params: {type(e).__name__}: {e}") from None
    finally:
        ckptr.close()
    extras = _load_extras(root / EXTRAS) if (root / EXTRAS).is_file() else {}
    return cfg, _to_numpy(params), extras


def _to_numpy(tree):
    return {k: _to_numpy(v) if isinstance(v, dict) else np.asarray(v) for k, v in tree.items()}


def read_torch(ckpt_path, strict: bool = True, **infer_kw) -> tuple[PolicyConfig, dict, dict]:
    """A torch checkpoint -> ``(cfg, params, extras)``; ``infer_kw`` go to :func:`infer_config`."""
    state_dict = read_state_dict(ckpt_path)
    cfg = infer_config(state_dict, **infer_kw)
    check_state_dict(state_dict, cfg, strict=strict)
    if strict:
        check_values(state_dict)
    params, extras = torch_to_flax(state_dict, cfg)
    return cfg, params, extras


def convert(ckpt_path, out_dir, strict: bool = True, overwrite: bool = False, **infer_kw) -> PolicyConfig:
    """Convert a torch checkpoint to a converted directory; returns the inferred config."""
    cfg, params, extras = read_torch(ckpt_path, strict=strict, **infer_kw)
    save_converted(out_dir, cfg, params, extras, overwrite=overwrite)
    return cfg


def load_policy(path, strict: bool = True, **infer_kw) -> tuple[PolicyConfig, dict]:
    """``(cfg, params)`` from a torch checkpoint file or a converted directory.

    ``strict`` and ``infer_kw`` (see :func:`infer_config`) apply to torch files only.
    """
    if Path(path).is_dir():
        cfg, params, _ = load_converted(path)
    else:
        cfg, params, _ = read_torch(path, strict=strict, **infer_kw)
    return cfg, params


def to_state_dict(cfg: PolicyConfig, params: dict, extras: dict | None = None) -> dict[str, np.ndarray]:
    """Flax params (+ extras) -> a flat torch state_dict in NavDP's key order."""
    flat = flax_to_torch(params, extras)
    expected = expected_torch_shapes(cfg)
    order = [*(k for k in expected if k in flat), *(k for k in flat if k not in expected)]
    return {k: flat[k] for k in order}


def export(src_dir, ckpt_path) -> None:
    """Write a converted directory back as a flat torch state_dict checkpoint."""
    cfg, params, extras = load_converted(src_dir)
    write_state_dict(to_state_dict(cfg, params, extras), ckpt_path)
