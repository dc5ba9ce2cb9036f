"""Read, check and convert NavDP PyTorch checkpoints (no torch needed) to Flax params and back."""
from .convert import convert, export, load_converted, load_policy, read_torch, save_converted, to_state_dict
from .mapping import (
    TABLE,
    Mismatch,
    check_state_dict,
    expected_flax_shapes,
    expected_torch_shapes,
    flax_path,
    flax_to_torch,
    infer_config,
    torch_key,
    torch_to_flax,
)
from .torch_reader import CheckpointError, read_state_dict
from .torch_writer import write_state_dict

__all__ = [
    "TABLE",
    "CheckpointError",
    "Mismatch",
    "check_state_dict",
    "convert",
    "expected_flax_shapes",
    "expected_torch_shapes",
    "export",
    "flax_path",
    "flax_to_torch",
    "infer_config",
    "load_converted",
    "load_policy",
    "read_state_dict",
    "read_torch",
    "save_converted",
    "to_state_dict",
    "torch_key",
    "torch_to_flax",
    "write_state_dict",
]
