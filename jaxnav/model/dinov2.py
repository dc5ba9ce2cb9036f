"""DINOv2 ViT (ViT-S/14 in NavDP) with torch's exact bicubic position-embedding resize."""
from __future__ import annotations

import functools

import numpy as np
import jax.numpy as jnp
import flax.linen as nn

from jaxnav.config import ViTConfig
from jaxnav.model.layers import Dtype, attend, layer_norm

CUBIC_A = -0.75  # torch's cubic convolution coefficient


def _cubic_weights(t: np.float32) -> list:
    """torch's ``get_cubic_upsample_coefficients``, in float32 as torch runs it for float tensors."""
    a, one, two = np.float32(CUBIC_A), np.float32(1), np.float32(2)

    def near(x):  # |x| <= 1
        return ((a + two) * x - (a + np.float32(3))) * x * x + one

    def far(x):  # 1 < |x| < 2
        return ((a * x - np.float32(5) * a) * x + np.float32(8) * a) * x - np.float32(4) * a

    return [far(t + one), near(t), near(one - t), far(two - t)]


@functools.lru_cache(maxsize=None)
def bicubic_matrix(src: int, scale: float) -> np.ndarray:
    """[floor(src*scale), src] matrix of torch ``F.interpolate(mode="bicubic", scale_factor=scale,
    align_corners=False, antialias=False)`` along one axis: source coordinates use the given
    scale (not the size ratio), border taps are clamped, arithmetic in float32 like torch's."""
    dst = int(np.floor(src * scale))
    ratio = np.float32(1.0 / scale)
    m = np.zeros((dst, src), np.float32)
    for i in range(dst):
        x = ratio * (np.float32(i) + np.float32(0.5)) - np.float32(0.5)
        x0 = int(np.floor(x))
        for tap, w in zip(range(x0 - 1, x0 + 3), _cubic_weights(x - np.float32(x0))):
            m[i, min(max(tap, 0), src - 1)] += w
    return m


def resize_pos_embed(pos_embed: jnp.ndarray, grid: int) -> jnp.ndarray:
    """DINOv2's ``interpolate_pos_encoding``: [1, 1 + S*S, D] -> [1, 1 + grid*grid, D]."""
    src = int(round((pos_embed.shape[1] - 1) ** 0.5))
    if src == grid:
        return pos_embed
    m = bicubic_matrix(src, (grid + 0.1) / src)
    if m.shape[0] != grid:
        raise ValueError(f"bicubic resize of a {src}x{src} grid gives {m.shape[0]}, expected {grid}")
    m = jnp.asarray(m, jnp.float32)
    patch = pos_embed[0, 1:].reshape(src, src, -1)
    patch = jnp.einsum("iy,jx,yxd->ijd", m, m, patch, precision="highest").reshape(1, grid * grid, -1)
    return jnp.concatenate([pos_embed[:, :1], patch.astype(pos_embed.dtype)], axis=1)


class LayerScale(nn.Module):
    dim: int

    @nn.compact
    def __call__(self, x):
        return x * self.param("gamma", nn.initializers.constant(1e-1), (self.dim,)).astype(x.dtype)


class Attention(nn.Module):
    cfg: ViTConfig
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        d, h = self.cfg.width, self.cfg.heads
        qkv = nn.Dense(3 * d, dtype=self.dtype, name="qkv")(x)
        q, k, v = jnp.split(qkv.reshape(*x.shape[:-1], 3, h, d // h), 3, axis=-3)
        out = attend(q.squeeze(-3), k.squeeze(-3), v.squeeze(-3))
        return nn.Dense(d, dtype=self.dtype, name="proj")(out.reshape(x.shape))


class Mlp(nn.Module):
    cfg: ViTConfig
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = nn.gelu(nn.Dense(self.cfg.mlp, dtype=self.dtype, name="fc1")(x), approximate=False)
        return nn.Dense(self.cfg.width, dtype=self.dtype, name="fc2")(x)


class Block(nn.Module):
    cfg: ViTConfig
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        c = self.cfg
        x = x + LayerScale(c.width, name="ls1")(Attention(c, self.dtype, name="attn")(layer_norm(c.ln_eps, "norm1")(x)))
        return x + LayerScale(c.width, name="ls2")(Mlp(c, self.dtype, name="mlp")(layer_norm(c.ln_eps, "norm2")(x)))


class PatchEmbed(nn.Module):
    cfg: ViTConfig
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        p = self.cfg.patch
        proj = nn.Conv(self.cfg.width, (p, p), strides=(p, p), padding="VALID", dtype=self.dtype, name="proj")
        y = proj(x)
        return y.reshape(*y.shape[:-3], -1, y.shape[-1])


class DinoViT(nn.Module):
    """images [..., H, W, C] (already normalised as the caller wants) -> patch tokens [..., N, D]."""

    cfg: ViTConfig
    grid: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        c = self.cfg
        cls = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, c.width))
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (1, c.pos_tokens, c.width))
        self.param("mask_token", nn.initializers.zeros, (1, c.width))  # unused, carried for the port
        lead = x.shape[:-3]
        x = PatchEmbed(c, self.dtype, name="patch_embed")(x.reshape(-1, *x.shape[-3:]))
        x = jnp.concatenate([jnp.broadcast_to(cls, (x.shape[0], 1, c.width)).astype(x.dtype), x], axis=1)
        x = x + resize_pos_embed(pos, self.grid).astype(x.dtype)
        for i in range(c.depth):
            x = Block(c, self.dtype, name=f"blocks_{i}")(x)
        x = layer_norm(c.ln_eps, "norm")(x)[:, 1:]
        return x.reshape(*lead, *x.shape[1:])
