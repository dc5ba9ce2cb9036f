"""Frozen configuration dataclasses and presets.

Derived sizes are properties, never stored: a config is exactly what a user set.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass(frozen=True)
class ViTConfig:
    """A DINOv2-style ViT (ViT-S/14 by default)."""

    patch: int = 14
    width: int = 384
    depth: int = 12
    heads: int = 6
    mlp: int = 1536
    pos_grid: int = 37  # side of the pretrained position-embedding grid (518 px / 14)
    ln_eps: float = 1e-6

    @property
    def pos_tokens(self) -> int:
        return 1 + self.pos_grid**2


@dataclass(frozen=True)
class PolicyConfig:
    """The NavDP policy's architecture."""

    image_size: int = 224
    memory_size: int = 8  # RGB frames in the history
    predict_size: int = 24  # waypoints per trajectory
    token_dim: int = 384
    heads: int = 8
    decoder_depth: int = 16
    decoder_ff: int = 1536
    former_depth: int = 2
    former_ff: int = 2048
    queries_per_frame: int = 16
    vit: ViTConfig = field(default_factory=ViTConfig)
    pixel_goal: bool = True  # has pixel_encoder
    image_goal: bool = True  # has image_encoder
    diffusion_steps: int = 10
    num_samples: int = 16  # G, candidates per observation
    action_dim: int = 3

    def __post_init__(self):
        if self.vit.width != self.token_dim:
            raise ValueError(f"vit.width ({self.vit.width}) must equal token_dim ({self.token_dim})")
        if self.image_size % self.vit.patch:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch {self.vit.patch}")
        if self.token_dim % self.heads or self.token_dim % self.vit.heads:
            raise ValueError(f"token_dim ({self.token_dim}) must be divisible by heads ({self.heads}) "
                             f"and vit.heads ({self.vit.heads})")

    @property
    def grid(self) -> int:
        return self.image_size // self.vit.patch

    @property
    def tokens_per_frame(self) -> int:
        return self.grid**2

    @property
    def num_queries(self) -> int:
        return self.memory_size * self.queries_per_frame

    @property
    def former_positions(self) -> int:
        return (self.memory_size + 1) * self.tokens_per_frame

    @property
    def cond_len(self) -> int:
        """Conditioning tokens: time, 3 goal tokens, memory."""
        return 4 + self.num_queries

    def replace(self, **kw) -> "PolicyConfig":
        return dataclasses.replace(self, **kw)


def navdp() -> PolicyConfig:
    """The released NavDP checkpoint's architecture."""
    return PolicyConfig()


def tiny() -> PolicyConfig:
    """Same structure as NavDP, small enough for CPU tests."""
    return PolicyConfig(
        image_size=28,
        memory_size=2,
        token_dim=32,
        heads=4,
        decoder_depth=6,
        decoder_ff=64,
        former_depth=1,
        former_ff=64,
        queries_per_frame=4,
        vit=ViTConfig(width=32, depth=2, heads=2, mlp=64, pos_grid=3),
    )


def navdp_small() -> PolicyConfig:
    """NavDP's structure (two ViT encoders, fusion former, 8 frames of memory, 16 decoder layers,
    so FT2/FT5/FT-All keep their meaning) at a width and image size that fit a 16 MB float32
    checkpoint; point goals only."""
    return PolicyConfig(
        image_size=112,
        token_dim=96,
        heads=4,
        decoder_ff=384,
        former_ff=384,
        queries_per_frame=4,
        vit=ViTConfig(width=96, depth=4, heads=4, mlp=384, pos_grid=8),
        pixel_goal=False,
        image_goal=False,
    )


POLICY_PRESETS = {"navdp": navdp, "navdp-small": navdp_small, "tiny": tiny}


def policy_preset(name: str) -> PolicyConfig:
    try:
        return POLICY_PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown policy preset {name!r}; choose from {sorted(POLICY_PRESETS)}") from None


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def policy_from_dict(d: dict) -> PolicyConfig:
    d = dict(d)
    vit = ViTConfig(**d.pop("vit", {}))
    known = {f.name for f in dataclasses.fields(PolicyConfig)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown PolicyConfig fields: {sorted(unknown)}")
    return PolicyConfig(vit=vit, **d)
