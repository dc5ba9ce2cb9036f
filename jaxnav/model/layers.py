"""Building blocks whose parameters mirror torch's layouts.

``MultiheadAttention`` keeps torch's packed ``in_proj_weight`` (3D, D) so the checkpoint
port copies it unchanged; every other weight follows the usual Flax layouts (``kernel`` is
the transposed torch ``weight``).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

Dtype = Any
NEG_INF = -1e30


def layer_norm(eps: float, name: str | None = None) -> nn.LayerNorm:
    """torch.nn.LayerNorm semantics (two-pass variance)."""
    return nn.LayerNorm(epsilon=eps, use_fast_variance=False, name=name)


def attend(q: jnp.ndarray, k: jnp.ndarray, v: jnp.ndarray, bias: jnp.ndarray | None = None) -> jnp.ndarray:
    """Scaled dot-product attention.

    q: [..., T, H, hd], k/v: [..., S, H, hd], bias: broadcastable to [..., H, T, S].
    Logits and softmax are computed in float32. Returns [..., T, H, hd].
    """
    scale = q.shape[-1] ** -0.5
    logits = jnp.einsum("...thd,...shd->...hts", q * jnp.asarray(scale, q.dtype), k,
                        preferred_element_type=jnp.float32)
    if bias is not None:
        logits = logits + bias
    weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("...hts,...shd->...thd", weights, v)


class PositionEmbedding(nn.Module):
    """A learned table used whole, as NavDP's ``LearnablePositionalEncoding``."""

    num: int
    dim: int

    def setup(self):
        self.position_embedding = nn.Embed(self.num, self.dim, embedding_init=nn.initializers.normal(0.02))

    def __call__(self) -> jnp.ndarray:
        return self.position_embedding.embedding


class MultiheadAttention(nn.Module):
    """torch.nn.MultiheadAttention (batch-first) with key/value projection exposed."""

    dim: int
    heads: int
    dtype: Dtype = jnp.float32

    def setup(self):
        self.in_proj_weight = self.param("in_proj_weight", nn.initializers.xavier_uniform(), (3 * self.dim, self.dim))
        self.in_proj_bias = self.param("in_proj_bias", nn.initializers.zeros, (3 * self.dim,))
        self.out_proj = nn.Dense(self.dim, dtype=self.dtype)

    def _project(self, x: jnp.ndarray, first: int, last: int) -> list[jnp.ndarray]:
        """Projections ``first``..``last - 1`` (0 = q, 1 = k, 2 = v) of x [..., S, D] in one matmul
        (packed like torch, so XLA has no slices of the weight to merge), each [..., S, H, hd]."""
        d = self.dim
        w = self.in_proj_weight[first * d:last * d].astype(self.dtype)
        b = self.in_proj_bias[first * d:last * d].astype(self.dtype)
        y = jnp.einsum("...sd,ed->...se", x.astype(self.dtype), w) + b
        return [p.reshape(*p.shape[:-1], self.heads, d // self.heads) for p in jnp.split(y, last - first, axis=-1)]

    def kv(self, memory: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Keys and values of ``memory`` [..., S, D] -> two [..., S, H, hd]."""
        k, v = self._project(memory, 1, 3)
        return k, v

    def __call__(self, x: jnp.ndarray, memory: jnp.ndarray | None = None,
                 kv: tuple[jnp.ndarray, jnp.ndarray] | None = None, bias: jnp.ndarray | None = None) -> jnp.ndarray:
        """Attend from x [..., T, D] to ``memory`` (default x) or precomputed ``kv``."""
        if kv is None and memory is None:
            q, *kv = self._project(x, 0, 3)
        else:
            kv = self.kv(memory) if kv is None else kv
            (q,) = self._project(x, 0, 1)
        out = attend(q, *kv, bias=bias)
        return self.out_proj(out.reshape(*out.shape[:-2], self.dim))


def causal_bias(n: int) -> jnp.ndarray:
    """[n, n] additive mask: 0 on and below the diagonal, -inf above (torch's causal mask)."""
    return jnp.where(jnp.tril(jnp.ones((n, n), bool)), 0.0, NEG_INF).astype(jnp.float32)
