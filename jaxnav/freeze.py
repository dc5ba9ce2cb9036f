"""Selective fine-tuning: which NavDP parameters train, and an optimiser for only those.

Presets (params tree as in the torch state_dict, Flax layout; an outer 'params' key is
allowed):
  FT2, FT5: `decoder/layers_{D-N}` .. `decoder/layers_{D-1}` (N = 2, 5; D = decoder
    depth) and `action_head` train.
  FT-All: all D decoder layers and `action_head` train.
Always frozen: the encoders ('rgbd_encoder', 'point_encoder', 'pixel_encoder',
'image_encoder'), 'input_embed', 'cond_pos_embed', 'out_pos_embed', the final
'layernorm', 'critic_head' and the unused template 'decoder_layer'.

Training uses `partition`: gradients and the optimiser see only the trainable subtree, so
frozen leaves hold no optimiser state and come back from `merge` bit-identical.
"""
from __future__ import annotations

import re

import jax
import numpy as np
import optax
from flax import traverse_util

PRESETS: dict[str, int | None] = {"FT2": 2, "FT5": 5, "FT-All": None}  # None: all layers

_LAYER = re.compile(r"layers_(\d+)")


def _keys(path) -> tuple[str, ...]:
    keys = tuple(str(getattr(k, "key", getattr(k, "name", k))) for k in path)
    return keys[1:] if keys[:1] == ("params",) else keys


def decoder_depth(params) -> int:
    """Number of `decoder/layers_i` in params."""
    tree = params.get("params", params)
    return sum(1 for k in tree["decoder"] if _LAYER.fullmatch(k))


def trainable_mask(params, preset_or_n: str | int = "FT5"):
    """Pytree of bool like params: True for the trainable leaves of a preset or of the
    top `preset_or_n` decoder layers (an int) plus the action head."""
    depth = decoder_depth(params)
    if isinstance(preset_or_n, str) and preset_or_n not in PRESETS:
        raise ValueError(f"unknown fine-tuning preset {preset_or_n!r}; one of {sorted(PRESETS)} or a layer count")
    n = PRESETS[preset_or_n] if isinstance(preset_or_n, str) else preset_or_n
    n = depth if n is None else n
    if not 0 <= n <= depth:
        raise ValueError(f"cannot train {n} of {depth} decoder layers")
    top = {f"layers_{i}" for i in range(depth - n, depth)}

    def trainable(path, _):
        k = _keys(path)
        return k[0] == "action_head" or (k[0] == "decoder" and len(k) > 1 and k[1] in top)

    return jax.tree_util.tree_map_with_path(trainable, params)


def count_trainable(params, mask) -> int:
    """Number of trainable numbers (works on arrays and jax.ShapeDtypeStruct leaves)."""
    sizes = jax.tree.map(lambda p, m: int(np.prod(p.shape)) if m else 0, params, mask)
    return sum(jax.tree.leaves(sizes))


def partition(params, mask) -> tuple[dict, dict]:
    """Split nested-dict params into (trainable, frozen) nested dicts, each holding only
    its own leaves."""
    flat = traverse_util.flatten_dict(params)
    flat_mask = traverse_util.flatten_dict(mask)
    trainable = {k: v for k, v in flat.items() if flat_mask[k]}
    frozen = {k: v for k, v in flat.items() if not flat_mask[k]}
    return traverse_util.unflatten_dict(trainable), traverse_util.unflatten_dict(frozen)


def merge(trainable, frozen) -> dict:
    """Inverse of `partition`."""
    flat = traverse_util.flatten_dict(frozen)
    flat.update(traverse_util.flatten_dict(trainable))
    return traverse_util.unflatten_dict(flat)


def make_optimizer(cfg) -> optax.GradientTransformation:
    """Global-norm clip then AdamW, for the trainable subtree of `partition`.

    cfg: anything with grad_clip, lr and weight_decay (e.g. `jaxnav.grpo.GRPOConfig`).
    The clip norm is over the trainable gradients only.
    """
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.adamw(cfg.lr, weight_decay=cfg.weight_decay),
    )
