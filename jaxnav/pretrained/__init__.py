"""Policies shipped with the package (converted directories, see ``checkpoints_port.convert``).

``navdp_small/``: the ``navdp-small`` preset pretrained by ``experiments/pretrain.py`` on
geodesic-expert data; ``navdp_small/MODEL_CARD.md`` gives the command, seed, scenes and data.
"""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent


def path(name: str = "navdp_small") -> Path:
    """Directory of a shipped policy; a clear error when it is not installed."""
    p = ROOT / name
    if not (p / "config.json").is_file():
        known = sorted(d.name for d in ROOT.iterdir() if (d / "config.json").is_file())
        raise FileNotFoundError(f"no shipped policy {name!r} in {ROOT} (found: {known or 'none'})")
    return p


def resolve(source: str) -> str:
    """A policy source with ``pretrained:NAME`` replaced by that policy's directory."""
    return str(path(source.split(":", 1)[1])) if source.startswith("pretrained:") else source
