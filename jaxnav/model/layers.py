"""Building blocks whose parameters mirror torch's layouts.

``MultiheadAttention`` keeps torch's packed ``in_proj_weight`` (3D, D) so the checkpoint
port copies it unchanged; every other weight follows the usual Flax layouts (``kernel`` is
the transposed torch ``weight``).
"""
from __future__ import annotations

import contextlib
import contextvars
from typing import Any, Iterator

import jax
import jax.numpy as jnp
import flax.linen as nn

Dtype = Any
NEG_INF = -1e30


def layer_norm(eps: float, name: str | None = None) -> nn.LayerNorm:
    """torch.nn.LayerNorm semantics (two-pass variance)."""
    return nn.LayerNorm(epsilon=eps, use_fast_variance=False, name=name)


ATTENTION_KERNELS = ("einsum", "reduce", "xla", "cudnn")
REDUCE_MAX_PAIRS = 4096  # `reduce` attends by products only below this T x S; longer attentions: einsum
_KERNEL = contextvars.ContextVar("jaxnav_attention_kernel", default="einsum")


@contextlib.contextmanager
def attention_kernel(kernel: str) -> Iterator[None]:
    """The kernel `attend` traces inside: ``einsum`` (default: float32 logits and softmax),
    ``reduce`` (the same sums as broadcast products reduced over the head dimension, with the
    heads kept last: no head transposes and no matmuls, in float32 whatever the matmul precision;
    for attentions with T x S below `REDUCE_MAX_PAIRS`, whichever module they are in: at NavDP
    and navdp-small size the decoder's and, at navdp-small, the fusion former's self-attention;
    longer ones use ``einsum``), or
    ``jax.nn.dot_product_attention``'s ``xla`` or ``cudnn`` (fused; bf16 on a GPU only).
    Read at trace time: a jitted caller must be keyed on it (`jaxnav.sampler` keys it on the
    precision name)."""
    if kernel not in ATTENTION_KERNELS:
        raise ValueError(f"attention kernel must be one of {ATTENTION_KERNELS}, got {kernel!r}")
    token = _KERNEL.set(kernel)
    try:
        yield
    finally:
        _KERNEL.reset(token)


def attend(q: jnp.ndarray, k: jnp.ndarray, v: jnp.ndarray, bias: jnp.ndarray | None = None) -> jnp.ndarray:
    """Scaled dot-product attention.

    q: [..., T, H, hd], k/v: [..., S, H, hd], bias: broadcastable to [..., H, T, S].
    Logits and softmax are computed in float32 (with the default ``einsum`` kernel, see
    `attention_kernel`). Returns [..., T, H, hd].
    """
    if _KERNEL.get() == "reduce" and q.shape[-3] * k.shape[-3] < REDUCE_MAX_PAIRS:
        return _reduce_attend(q, k, v, bias)
    if _KERNEL.get() in ("xla", "cudnn"):
        return _fused_attend(q, k, v, bias, _KERNEL.get())
    scale = q.shape[-1] ** -0.5
    logits = jnp.einsum("...thd,...shd->...hts", q * jnp.asarray(scale, q.dtype), k,
                        preferred_element_type=jnp.float32)
    if bias is not None:
        logits = logits + bias
    weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("...hts,...shd->...thd", weights, v)


def _reduce_attend(q, k, v, bias) -> jnp.ndarray:
    """`attend` with logits [..., T, S, H] = sum over hd of q k and the output a sum over S of
    weights x v (both in float32): elementwise products and reductions that XLA fuses, heads last
    throughout."""
    scale = q.shape[-1] ** -0.5
    qf, kf = (q * jnp.asarray(scale, q.dtype)).astype(jnp.float32), k.astype(jnp.float32)
    logits = jnp.sum(qf[..., :, None, :, :] * kf[..., None, :, :, :], axis=-1)
    if bias is not None:
        logits = logits + _heads_last(bias)
    weights = jax.nn.softmax(logits, axis=-2).astype(v.dtype).astype(jnp.float32)  # rounded as einsum's
    out = jnp.sum(weights[..., None] * v.astype(jnp.float32)[..., None, :, :, :], axis=-3)
    return out.astype(v.dtype)


def _heads_last(bias: jnp.ndarray) -> jnp.ndarray:
    """A bias broadcastable to [..., H, T, S] as one broadcastable to [..., T, S, H]."""
    if bias.ndim < 3:
        return bias[..., None]
    return jnp.moveaxis(bias, -3, -1)


def _fused_attend(q, k, v, bias, implementation: str) -> jnp.ndarray:
    """`attend` through ``jax.nn.dot_product_attention``: leading dims flattened to one batch
    (k/v broadcast to q's), a bias of at most [T, S] shared by every batch row and head."""
    if bias is not None and bias.ndim > 2:
        raise ValueError(f"the fused attention kernels take a bias of at most [T, S], got shape {bias.shape}")
    lead = q.shape[:-3]
    k, v = (jnp.broadcast_to(x, lead + x.shape[-3:]) for x in (k, v))
    flat = lambda x: x.reshape((-1,) + x.shape[-3:])
    if bias is not None:
        bias = jnp.broadcast_to(bias, (1, 1, q.shape[-3], k.shape[-3])).astype(q.dtype)
    out = jax.nn.dot_product_attention(flat(q), flat(k), flat(v), bias=bias, implementation=implementation)
    return out.reshape(q.shape)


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
