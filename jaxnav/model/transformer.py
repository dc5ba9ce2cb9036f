"""torch.nn.TransformerDecoderLayer in its two flavours used by NavDP.

* ``PostNormLayer``: torch defaults (post-norm, ReLU), the RGB-D fusion former.
* ``PreNormLayer``: ``norm_first=True``, exact GELU, the action decoder. Its cross-attention
  keys/values can be precomputed once per observation (``cross_kv``).
"""
from __future__ import annotations

import jax.numpy as jnp
import flax.linen as nn

from jaxnav.model.layers import Dtype, MultiheadAttention, layer_norm

TORCH_LN_EPS = 1e-5


class _DecoderLayerBase(nn.Module):
    dim: int
    heads: int
    hidden: int
    activation: str
    dtype: Dtype = jnp.float32

    def setup(self):
        self.self_attn = MultiheadAttention(self.dim, self.heads, self.dtype)
        self.multihead_attn = MultiheadAttention(self.dim, self.heads, self.dtype)
        self.linear1 = nn.Dense(self.hidden, dtype=self.dtype)
        self.linear2 = nn.Dense(self.dim, dtype=self.dtype)
        self.norm1 = layer_norm(TORCH_LN_EPS)
        self.norm2 = layer_norm(TORCH_LN_EPS)
        self.norm3 = layer_norm(TORCH_LN_EPS)

    def ff(self, x):
        h = self.linear1(x)
        h = nn.relu(h) if self.activation == "relu" else nn.gelu(h, approximate=False)
        return self.linear2(h)

    def cross_kv(self, memory):
        """Keys/values of the conditioning tokens [..., S, D] for this layer."""
        return self.multihead_attn.kv(memory)


class PostNormLayer(_DecoderLayerBase):
    activation: str = "relu"

    def __call__(self, x, memory):
        x = self.norm1(x + self.self_attn(x))
        x = self.norm2(x + self.multihead_attn(x, memory))
        return self.norm3(x + self.ff(x))


class PreNormLayer(_DecoderLayerBase):
    activation: str = "gelu"

    def __call__(self, x, kv, self_bias=None, cross_bias=None):
        """x [..., T, D]; kv: this layer's cross keys/values, each [..., S, H, hd]."""
        x = x + self.self_attn(self.norm1(x), bias=self_bias)
        x = x + self.multihead_attn(self.norm2(x), kv=kv, bias=cross_bias)
        return x + self.ff(self.norm3(x))
