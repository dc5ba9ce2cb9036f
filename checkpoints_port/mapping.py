"""NavDP torch state_dict keys <-> Flax param paths, expected shapes, and config inference.

Flax params here are the bare nested dict (the tree that Flax keeps under ``'params'``).
A Flax path is the torch key split at ``.``, with list indices joined to the list's name
(``decoder.layers.3`` -> ``decoder/layers_3``) and the leaf renamed / re-laid-out by the first
row of ``TABLE`` whose pattern matches the end of the key. Keys under ``decoder_layer.`` (a
template layer NavDP registers but never calls) are no Flax params: they travel as
``extras``, numpy arrays keyed by torch key, so that an export gives them back unchanged.
(The inverse reads ``name_N`` as ``name.N``: no torch module name may end in ``_<digits>``.)
"""
from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from jaxnav.config import PolicyConfig, ViTConfig

from .torch_reader import CheckpointError


class Rule(NamedTuple):
    pattern: str  # matches the end of a torch key, at a '.' boundary
    flax_leaf: str | None  # None: the torch leaf name is kept
    axes: tuple | None  # flax array = torch array.transpose(axes); None: same layout


# fmt: off
TABLE = (
    #    torch key ends with                              flax leaf     layout
    Rule(r"patch_embed\.proj\.weight",                    "kernel",     (2, 3, 1, 0)),  # (O,I,kh,kw) -> (kh,kw,I,O)
    Rule(r"position_embedding\.weight",                   "embedding",  None),
    Rule(r"(?:norm\d*|layernorm)\.weight",                "scale",      None),          # LayerNorm
    Rule(r"in_proj_weight|in_proj_bias",                  None,         None),          # MultiheadAttention (q,k,v)
    Rule(r"cls_token|pos_embed|mask_token|ls[12]\.gamma", None,         None),          # DINOv2 ViT
    Rule(r"weight",                                       "kernel",     (1, 0)),        # Linear: (out,in) -> (in,out)
    Rule(r"bias",                                         "bias",       None),
)
# fmt: on
EXTRA_PREFIXES = ("decoder_layer.",)
_COMPILED = [(re.compile(rf"(?:^|\.)(?:{r.pattern})$"), r) for r in TABLE]
_TORCH_LEAF = {"kernel": "weight", "scale": "weight", "embedding": "weight"}
_INDEXED = re.compile(r"^(.*\D)_(\d+)$")


def is_extra(key: str) -> bool:
    return key.startswith(EXTRA_PREFIXES)


def _rule(key: str) -> Rule:
    for regex, rule in _COMPILED:
        if regex.search(key):
            return rule
    raise CheckpointError(f"no mapping rule for torch key {key!r}")


def flax_path(key: str) -> tuple[str, ...]:
    """``'decoder.layers.3.norm1.weight'`` -> ``('decoder', 'layers_3', 'norm1', 'scale')``."""
    *modules, leaf = key.split(".")
    path: list[str] = []
    for part in modules:
        if part.isdigit() and path:
            path[-1] = f"{path[-1]}_{part}"
        else:
            path.append(part)
    return (*path, _rule(key).flax_leaf or leaf)


def torch_key(path: tuple[str, ...]) -> str:
    """Inverse of :func:`flax_path`."""
    *modules, leaf = path
    parts = [".".join(m.groups()) if (m := _INDEXED.match(p)) else p for p in modules]
    key = ".".join([*parts, _TORCH_LEAF.get(leaf, leaf)])
    if flax_path(key) != tuple(path):
        raise CheckpointError(f"no torch key maps to flax path {'/'.join(path)}")
    return key


def _axes(key: str, ndim: int) -> tuple | None:
    axes = _rule(key).axes
    if axes is not None and len(axes) != ndim:
        raise CheckpointError(f"{key}: expected a {len(axes)}-D weight, got {ndim}-D")
    return axes


def to_flax_array(key: str, arr: np.ndarray) -> np.ndarray:
    axes = _axes(key, arr.ndim)
    return arr if axes is None else np.ascontiguousarray(arr.transpose(axes))


def to_torch_array(key: str, arr: np.ndarray) -> np.ndarray:
    axes = _axes(key, arr.ndim)
    return arr if axes is None else np.ascontiguousarray(arr.transpose(np.argsort(axes)))


def flax_shape(key: str, shape: tuple) -> tuple:
    axes = _axes(key, len(shape))
    return tuple(shape) if axes is None else tuple(shape[a] for a in axes)


def _set(tree: dict, path: tuple, value):
    for part in path[:-1]:
        tree = tree.setdefault(part, {})
    tree[path[-1]] = value


def flatten(tree: Mapping, prefix: tuple = ()) -> dict[tuple, object]:
    """Nested mapping -> ``{path tuple: leaf}``."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, (*prefix, k)))
        else:
            out[(*prefix, k)] = v
    return out


def torch_to_flax(state_dict: Mapping, cfg: PolicyConfig | None = None) -> tuple[dict, dict]:
    """``{torch key: array}`` -> ``(flax params, extras)``.

    Extras are the ``decoder_layer.*`` arrays and, when ``cfg`` is given, every key the
    config does not expect (kept so that an export returns them).
    """
    expected = expected_torch_shapes(cfg) if cfg is not None else None
    params: dict = {}
    extras = {}
    for key, value in state_dict.items():
        arr = np.asarray(value)
        if is_extra(key) or (expected is not None and key not in expected):
            extras[key] = arr
        else:
            _set(params, flax_path(key), to_flax_array(key, arr))
    return params, extras


def flax_to_torch(params: Mapping, extras: Mapping | None = None) -> dict[str, np.ndarray]:
    """``(flax params, extras)`` -> flat ``{torch key: numpy array}``."""
    out = {}
    for path, value in flatten(params).items():
        key = torch_key(path)
        out[key] = to_torch_array(key, np.asarray(value))
    for key, value in (extras or {}).items():
        if key in out:
            raise CheckpointError(f"extra {key!r} duplicates a param")
        out[key] = np.asarray(value)
    return out


# ---- expected shapes ------------------------------------------------------------------


def _linear(prefix: str, out: int, inp: int) -> dict:
    return {f"{prefix}.weight": (out, inp), f"{prefix}.bias": (out,)}


def _norm(prefix: str, d: int) -> dict:
    return {f"{prefix}.weight": (d,), f"{prefix}.bias": (d,)}


def _embedding(prefix: str, n: int, d: int) -> dict:
    return {f"{prefix}.position_embedding.weight": (n, d)}


def _mha(prefix: str, d: int) -> dict:
    """torch ``nn.MultiheadAttention`` (q, k, v stacked in ``in_proj``)."""
    return {
        f"{prefix}.in_proj_weight": (3 * d, d),
        f"{prefix}.in_proj_bias": (3 * d,),
        **_linear(f"{prefix}.out_proj", d, d),
    }


def _decoder_layer(prefix: str, d: int, ff: int) -> dict:
    """torch ``nn.TransformerDecoderLayer``."""
    return {
        **_mha(f"{prefix}.self_attn", d),
        **_mha(f"{prefix}.multihead_attn", d),
        **_linear(f"{prefix}.linear1", ff, d),
        **_linear(f"{prefix}.linear2", d, ff),
        **_norm(f"{prefix}.norm1", d),
        **_norm(f"{prefix}.norm2", d),
        **_norm(f"{prefix}.norm3", d),
    }


def _vit_block(prefix: str, v: ViTConfig) -> dict:
    w = v.width
    return {
        **_norm(f"{prefix}.norm1", w),
        **_linear(f"{prefix}.attn.qkv", 3 * w, w),
        **_linear(f"{prefix}.attn.proj", w, w),
        f"{prefix}.ls1.gamma": (w,),
        **_norm(f"{prefix}.norm2", w),
        **_linear(f"{prefix}.mlp.fc1", v.mlp, w),
        **_linear(f"{prefix}.mlp.fc2", w, v.mlp),
        f"{prefix}.ls2.gamma": (w,),
    }


def _vit(prefix: str, v: ViTConfig, in_channels: int) -> dict:
    """DINOv2 ViT (DepthAnythingV2 ``pretrained``)."""
    w = v.width
    shapes = {
        f"{prefix}.cls_token": (1, 1, w),
        f"{prefix}.pos_embed": (1, v.pos_tokens, w),
        f"{prefix}.mask_token": (1, w),
        f"{prefix}.patch_embed.proj.weight": (w, in_channels, v.patch, v.patch),
        f"{prefix}.patch_embed.proj.bias": (w,),
    }
    for i in range(v.depth):
        shapes.update(_vit_block(f"{prefix}.blocks.{i}", v))
    return {**shapes, **_norm(f"{prefix}.norm", w)}


def _goal_encoder(prefix: str, vit_name: str, cfg: PolicyConfig, in_channels: int) -> dict:
    vit = _vit(f"{prefix}.{vit_name}", cfg.vit, in_channels)
    return {**vit, **_linear(f"{prefix}.project_layer", cfg.token_dim, cfg.vit.width)}


def expected_torch_shapes(cfg: PolicyConfig) -> dict[str, tuple]:
    """Every key of a NavDP state_dict for ``cfg`` with its shape, in NavDP's order."""
    d = cfg.token_dim
    shapes = {
        **_vit("rgbd_encoder.rgb_model", cfg.vit, 3),
        **_vit("rgbd_encoder.depth_model", cfg.vit, 3),
        **_embedding("rgbd_encoder.former_query", cfg.num_queries, d),
        **_embedding("rgbd_encoder.former_pe", cfg.former_positions, d),
    }
    for i in range(cfg.former_depth):
        shapes.update(_decoder_layer(f"rgbd_encoder.former_net.layers.{i}", d, cfg.former_ff))
    shapes.update(_linear("rgbd_encoder.project_layer", d, d))
    shapes.update(_linear("point_encoder", d, 3))
    if cfg.pixel_goal:
        shapes.update(_goal_encoder("pixel_encoder", "pixelgoal_encoder", cfg, 4))
    if cfg.image_goal:
        shapes.update(_goal_encoder("image_encoder", "imagegoal_encoder", cfg, 6))
    shapes.update(_decoder_layer("decoder_layer", d, cfg.decoder_ff))
    for i in range(cfg.decoder_depth):
        shapes.update(_decoder_layer(f"decoder.layers.{i}", d, cfg.decoder_ff))
    return {
        **shapes,
        **_linear("input_embed", d, cfg.action_dim),
        **_embedding("cond_pos_embed", cfg.cond_len, d),
        **_embedding("out_pos_embed", cfg.predict_size, d),
        **_norm("layernorm", d),
        **_linear("action_head", cfg.action_dim, d),
        **_linear("critic_head", 1, d),
    }


def expected_flax_shapes(cfg: PolicyConfig) -> dict:
    """Nested dict of the Flax param shapes that the torch keys of ``cfg`` map to."""
    tree: dict = {}
    for key, shape in expected_torch_shapes(cfg).items():
        if not is_extra(key):
            _set(tree, flax_path(key), flax_shape(key, shape))
    return tree


# ---- checks and inference -------------------------------------------------------------


def shapes_of(state_dict: Mapping) -> dict[str, tuple]:
    """``{key: array or shape}`` -> ``{key: shape tuple}``."""
    return {k: tuple(v.shape) if hasattr(v, "shape") else tuple(v) for k, v in state_dict.items()}


@dataclass(frozen=True)
class Mismatch:
    """How a state_dict differs from the keys and shapes a config expects."""

    missing: tuple[str, ...] = ()
    unexpected: tuple[str, ...] = ()
    misshaped: tuple[tuple[str, tuple, tuple], ...] = ()  # (key, found, expected)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.misshaped)

    def __str__(self) -> str:
        groups = []
        if self.missing:
            groups.append(f"{len(self.missing)} missing: {', '.join(self.missing)}")
        if self.unexpected:
            groups.append(f"{len(self.unexpected)} unexpected: {', '.join(self.unexpected)}")
        if self.misshaped:
            items = ", ".join(f"{k} {found} (expected {want})" for k, found, want in self.misshaped)
            groups.append(f"{len(self.misshaped)} mis-shaped: {items}")
        return "; ".join(groups) or "no problems"


def check_state_dict(state_dict: Mapping, cfg: PolicyConfig, strict: bool = True) -> Mismatch:
    """Compare keys and shapes with ``cfg``; raise CheckpointError naming every problem if strict."""
    found = shapes_of(state_dict)
    expected = expected_torch_shapes(cfg)
    mismatch = Mismatch(
        missing=tuple(k for k in expected if k not in found),
        unexpected=tuple(k for k in found if k not in expected),
        misshaped=tuple((k, s, expected[k]) for k, s in found.items() if k in expected and s != expected[k]),
    )
    if strict and not mismatch.ok:
        raise CheckpointError(f"state_dict does not match the config: {mismatch}")
    return mismatch


def check_values(state_dict: Mapping[str, np.ndarray]) -> None:
    """Raise CheckpointError naming every tensor that is not floating point or holds NaN / inf."""
    bad = [f"{k} ({np.asarray(v).dtype})" for k, v in state_dict.items() if not np.issubdtype(
        np.asarray(v).dtype, np.floating) and np.asarray(v).dtype.name != "bfloat16"]
    if bad:
        raise CheckpointError(f"tensors that are not floating point: {', '.join(bad)}")
    nonfinite = [k for k, v in state_dict.items() if not np.all(np.isfinite(np.asarray(v, np.float32)))]
    if nonfinite:
        raise CheckpointError(f"tensors holding NaN or inf: {', '.join(nonfinite)}")


def _vote(shapes: Mapping, what: str, pattern: str, axis: int, *more) -> int:
    """The size most keys matching ``pattern`` (and each further ``pattern, axis`` pair) have along
    ``axis``: one damaged tensor cannot set the config, so the strict check names it instead of every
    healthy one."""
    rules = [(re.compile(pattern), axis)] + [(re.compile(p), a) for p, a in zip(more[::2], more[1::2])]
    votes = Counter(s[a] for k, s in shapes.items() for r, a in rules if r.fullmatch(k) and len(s) > a)
    if not votes:
        raise CheckpointError(f"cannot infer {what}: no key like {pattern!r} with at least {axis + 1} dims")
    return votes.most_common(1)[0][0]


def _depth(shapes: Mapping, prefix: str) -> int:
    """1 + the largest N among keys ``prefix.N.*`` (0 if none)."""
    regex = re.compile(rf"^{re.escape(prefix)}\.(\d+)\.")
    return 1 + max((int(m.group(1)) for k in shapes if (m := regex.match(k))), default=-1)


def _memory_layout(positions: int, queries: int, patch: int, image_size, qpf) -> tuple[int, int, int]:
    """(memory_size, queries_per_frame, image_size) from former_pe / former_query rows.

    former_pe rows = (M + 1) * tokens_per_frame and former_query rows = M * qpf. Given
    image_size, M and qpf follow; otherwise qpf (default 16, as in NavDP) is assumed.
    """
    if image_size is not None:
        tokens = (image_size // patch) ** 2
        memory = positions // tokens - 1
        if image_size % patch or positions % tokens or memory < 1 or queries % memory:
            raise CheckpointError(
                f"former_pe rows {positions} / former_query rows {queries} do not fit image_size {image_size}"
            )
        if qpf is not None and queries != memory * qpf:
            raise CheckpointError(f"former_query rows {queries} != memory {memory} x queries_per_frame {qpf}")
        return memory, queries // memory, image_size
    qpf = 16 if qpf is None else qpf
    memory = queries // qpf
    tokens = positions // (memory + 1) if memory else 0
    grid = math.isqrt(tokens)
    if queries % qpf or memory < 1 or positions % (memory + 1) or grid * grid != tokens:
        raise CheckpointError(
            f"former_query rows {queries} / former_pe rows {positions} do not fit {qpf} queries per frame; "
            "pass image_size or queries_per_frame"
        )
    return memory, qpf, grid * patch


def infer_config(
    state_dict: Mapping, *, image_size: int | None = None, queries_per_frame: int | None = None,
    heads: int = 8, vit_heads: int = 6,
) -> PolicyConfig:
    """Infer a PolicyConfig from the keys and shapes of ``{key: array or shape}``.

    Read from shapes: widths, depths, feed-forward sizes, patch, position grid, waypoints,
    action dim, goal encoders present. Not stored: attention heads (``heads``,
    ``vit_heads``; NavDP's 8 and 6 by default), LayerNorm eps, diffusion steps, samples
    (config defaults). Of image_size and queries_per_frame one is assumed (qpf = 16 unless
    given) and the other derived, with memory_size, from former_pe / former_query rows.
    Each size is the majority over all keys that carry it, so a damaged tensor cannot set the config;
    :func:`check_state_dict` then names the odd ones.
    """
    shapes = shapes_of(state_dict)

    def get(key: str, rank: int) -> tuple:
        if key not in shapes:
            raise CheckpointError(f"cannot infer config: missing {key}")
        if len(shapes[key]) != rank:
            raise CheckpointError(f"cannot infer config: {key} has shape {shapes[key]}, expected {rank} dims")
        return shapes[key]

    vits, n = r"rgbd_encoder\.(rgb|depth)_model", r"\.\d+\."
    pos_rows = _vote(shapes, "the ViT position grid", rf"{vits}\.pos_embed", 1)
    vit = ViTConfig(
        patch=_vote(shapes, "the ViT patch", rf"{vits}\.patch_embed\.proj\.weight", 2),
        width=_vote(shapes, "the ViT width",
                    rf"{vits}\.(patch_embed\.proj\.bias|norm\.weight|blocks{n}norm[12]\.weight)", 0),
        depth=_depth(shapes, "rgbd_encoder.rgb_model.blocks"),
        heads=vit_heads,
        mlp=_vote(shapes, "the ViT MLP width", rf"{vits}\.blocks{n}mlp\.fc1\.(weight|bias)", 0),
        pos_grid=math.isqrt(max(pos_rows - 1, 0)),
    )
    if vit.pos_tokens != pos_rows:
        raise CheckpointError(f"rgbd_encoder.rgb_model.pos_embed rows {pos_rows} are not 1 + a square grid")
    memory, qpf, size = _memory_layout(
        get("rgbd_encoder.former_pe.position_embedding.weight", 2)[0],
        get("rgbd_encoder.former_query.position_embedding.weight", 2)[0],
        vit.patch, image_size, queries_per_frame,
    )
    try:
        return PolicyConfig(
            image_size=size,
            memory_size=memory,
            predict_size=get("out_pos_embed.position_embedding.weight", 2)[0],
            token_dim=_vote(shapes, "token_dim", rf"(layernorm|decoder\.layers{n}norm[123])\.weight", 0),
            heads=heads,
            decoder_depth=_depth(shapes, "decoder.layers"),
            decoder_ff=_vote(shapes, "decoder_ff", rf"decoder\.layers{n}linear1\.(weight|bias)", 0),
            former_depth=_depth(shapes, "rgbd_encoder.former_net.layers"),
            former_ff=_vote(shapes, "former_ff", rf"rgbd_encoder\.former_net\.layers{n}linear1\.(weight|bias)", 0),
            queries_per_frame=qpf,
            vit=vit,
            pixel_goal=any(k.startswith("pixel_encoder.") for k in shapes),
            image_goal=any(k.startswith("image_encoder.") for k in shapes),
            action_dim=_vote(shapes, "action_dim", r"action_head\.(weight|bias)", 0, r"input_embed\.weight", 1),
        )
    except ValueError as e:
        hint = " (heads are not stored in checkpoints: pass heads / vit_heads)" if "heads" in str(e) else ""
        raise CheckpointError(f"inferred config is invalid: {e}{hint}") from None
