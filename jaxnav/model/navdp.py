"""The NavDP policy in Flax.

Parameter paths mirror NavDP's torch state_dict: ``decoder.layers.3.linear1.weight`` is
``params["decoder"]["layers_3"]["linear1"]["kernel"]`` (transposed), LayerNorm ``weight`` is
``scale``, embeddings are ``.../position_embedding/embedding``, ``in_proj_weight`` keeps torch's
layout. ``checkpoints_port.mapping`` is the full table.

The module exposes the pieces the sampler and the RL update call separately (all via
``NavDP(cfg).apply({"params": p}, ..., method=...)``; ``jaxnav.policy`` wraps them):
encoders once per observation, cross-attention keys/values of the conditioning tokens once
per observation, the time token's once per step, then the decoder per candidate.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import jax
import jax.numpy as jnp
import flax.linen as nn

from jaxnav.config import PolicyConfig
from jaxnav.model.dinov2 import DinoViT
from jaxnav.model.layers import Dtype, PositionEmbedding, causal_bias
from jaxnav.model.transformer import TORCH_LN_EPS, PostNormLayer, PreNormLayer
from jaxnav.model.layers import layer_norm

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
GOAL_TOKENS = 3  # the goal embedding appears three times in the conditioning sequence


def time_embedding(t: jnp.ndarray, dim: int) -> jnp.ndarray:
    """NavDP's sinusoidal embedding: t [...] -> [..., dim] = [sin, cos]."""
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * -(math.log(10000.0) / (half - 1)))
    emb = jnp.asarray(t, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(emb), jnp.cos(emb)], axis=-1)


class Stack(nn.Module):
    """``nn.TransformerDecoder``'s ``layers`` list (no final norm)."""

    cfg: PolicyConfig
    depth: int
    hidden: int
    prenorm: bool
    dtype: Dtype = jnp.float32

    def setup(self):
        layer = PreNormLayer if self.prenorm else PostNormLayer
        self.layers = [layer(self.cfg.token_dim, self.cfg.heads, self.hidden, dtype=self.dtype)
                       for _ in range(self.depth)]

    def cross_kv(self, cond):
        return [layer.cross_kv(cond) for layer in self.layers]

    def __call__(self, x, memory):
        for layer in self.layers:
            x = layer(x, memory)
        return x

    def decode(self, x, kvs, self_bias=None, cross_bias=None, start: int = 0, stop: int | None = None):
        """Run pre-norm layers ``start:stop`` with per-layer cross keys/values ``kvs``."""
        for layer, kv in zip(self.layers[start:stop], kvs[start:stop]):
            x = layer(x, kv, self_bias, cross_bias)
        return x


class RGBDEncoder(nn.Module):
    cfg: PolicyConfig
    dtype: Dtype = jnp.float32

    def setup(self):
        c = self.cfg
        self.rgb_model = DinoViT(c.vit, c.grid, self.dtype)
        self.depth_model = DinoViT(c.vit, c.grid, self.dtype)
        self.former_query = PositionEmbedding(c.num_queries, c.token_dim)
        self.former_pe = PositionEmbedding(c.former_positions, c.token_dim)
        self.former_net = Stack(c, c.former_depth, c.former_ff, prenorm=False, dtype=self.dtype)
        self.project_layer = nn.Dense(c.token_dim, dtype=self.dtype)

    def __call__(self, images, depth):
        """images [B, M, H, W, 3] in [0, 1], depth [B, H, W, 1] metres -> memory [B, Q, D]."""
        b = images.shape[0]
        rgb = (images - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
        rgb_tokens = self.rgb_model(rgb).reshape(b, -1, self.cfg.token_dim)
        depth_tokens = self.depth_model(jnp.repeat(depth, 3, axis=-1))
        tokens = jnp.concatenate([rgb_tokens, depth_tokens], axis=1) + self.former_pe()
        query = jnp.broadcast_to(self.former_query(), (b, self.cfg.num_queries, self.cfg.token_dim))
        return self.project_layer(self.former_net(query, tokens))


class GoalViTEncoder(nn.Module):
    """``pixel_encoder`` / ``image_encoder``: a ViT over stacked channels, token mean, Linear."""

    cfg: PolicyConfig
    vit_name: str
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        tokens = DinoViT(self.cfg.vit, self.cfg.grid, self.dtype, name=self.vit_name)(x)
        return nn.Dense(self.cfg.token_dim, dtype=self.dtype, name="project_layer")(tokens.mean(axis=-2))


class NavDP(nn.Module):
    cfg: PolicyConfig
    dtype: Dtype = jnp.float32

    def setup(self):
        c = self.cfg
        d = c.token_dim
        self.rgbd_encoder = RGBDEncoder(c, self.dtype)
        self.point_encoder = nn.Dense(d, dtype=self.dtype)
        if c.pixel_goal:
            self.pixel_encoder = GoalViTEncoder(c, "pixelgoal_encoder", self.dtype)
        if c.image_goal:
            self.image_encoder = GoalViTEncoder(c, "imagegoal_encoder", self.dtype)
        self.decoder = Stack(c, c.decoder_depth, c.decoder_ff, prenorm=True, dtype=self.dtype)
        self.input_embed = nn.Dense(d, dtype=self.dtype)
        self.cond_pos_embed = PositionEmbedding(c.cond_len, d)
        self.out_pos_embed = PositionEmbedding(c.predict_size, d)
        self.layernorm = layer_norm(TORCH_LN_EPS)
        self.action_head = nn.Dense(c.action_dim, dtype=self.dtype)
        self.critic_head = nn.Dense(1, dtype=self.dtype)

    # -- encoders: once per observation ------------------------------------------------
    def encode_memory(self, images, depth):
        return self.rgbd_encoder(images, depth)

    def encode_point_goal(self, goal):
        """goal [B, 3] = (x, y, 1) in the robot frame -> [B, D]."""
        return self.point_encoder(goal)

    def encode_pixel_goal(self, mask, current_rgb):
        """mask [B, H, W, 1], current RGB [B, H, W, 3] in [0, 1] -> [B, D]."""
        return self.pixel_encoder(jnp.concatenate([mask, current_rgb], axis=-1))

    def encode_image_goal(self, goal_rgb, current_rgb):
        """goal and current RGB [B, H, W, 3] in [0, 1] -> [B, D]."""
        return self.image_encoder(jnp.concatenate([goal_rgb, current_rgb], axis=-1))

    # -- conditioning: keys/values once per observation (static) or per step (time) -----
    def static_cond_kv(self, goal_embed, memory):
        """Cross keys/values of the goal and memory tokens, per decoder layer.

        goal_embed [B, D], memory [B, Q, D] -> list (depth) of (k, v), each [B, 3 + Q, H, hd].
        """
        goal = jnp.broadcast_to(goal_embed[:, None], (goal_embed.shape[0], GOAL_TOKENS, goal_embed.shape[-1]))
        tokens = jnp.concatenate([goal.astype(memory.dtype), memory], axis=1) + self.cond_pos_embed()[1:]
        return self.decoder.cross_kv(tokens)

    def time_kv(self, t):
        """Cross keys/values of the time token for diffusion step ``t`` (scalar): list of (k, v) [1, H, hd]."""
        token = time_embedding(t, self.cfg.token_dim)[None] + self.cond_pos_embed()[:1]
        return self.decoder.cross_kv(token)

    # -- decoder: per candidate ---------------------------------------------------------
    def embed_actions(self, x):
        return self.input_embed(x) + self.out_pos_embed()

    def predict_noise(self, x, static_kv, time_kv):
        """Noise prediction for actions x [..., T, 3] given [..., S, H, hd] static and [1, H, hd] time kv."""
        kvs = [_join_kv(tk, sk) for tk, sk in zip(time_kv, static_kv)]
        h = self.decoder.decode(self.embed_actions(x), kvs, self_bias=causal_bias(self.cfg.predict_size))
        return self.action_head(self.layernorm(h))

    def critic_features(self, x, static_kv):
        """What ``critic_head`` reads for actions x [..., T, 3]: the token mean of the final
        layernorm of the decoder pass that attends to the memory tokens only -> [..., D].

        Equivalent to NavDP's pass with the first four (zero) conditioning tokens masked to -inf.
        """
        kvs = [(k[..., GOAL_TOKENS:, :, :], v[..., GOAL_TOKENS:, :, :]) for k, v in static_kv]
        return self.layernorm(self.decoder.decode(self.embed_actions(x), kvs)).mean(axis=-2)

    def critic(self, x, static_kv):
        """Critic value of actions x [..., T, 3] -> [...]."""
        return self.critic_head(self.critic_features(x, static_kv))[..., 0]

    def __call__(self, images, depth, goal, actions, t):
        """Touches every submodule (used by ``init``): noise prediction and critic for point goals."""
        memory = self.encode_memory(images, depth)
        current = images[:, -1]
        embeds = [self.encode_point_goal(goal)]
        if self.cfg.pixel_goal:
            embeds.append(self.encode_pixel_goal(depth, current))
        if self.cfg.image_goal:
            embeds.append(self.encode_image_goal(current, current))
        static = self.static_cond_kv(sum(embeds), memory)
        return self.predict_noise(actions, static, self.time_kv(t)), self.critic(actions, static)


def _join_kv(time_kv, static_kv):
    """Concatenate the time token's (k, v) [1, H, hd] in front of [..., S, H, hd]."""
    return tuple(jnp.concatenate([jnp.broadcast_to(t, s.shape[:-3] + t.shape).astype(s.dtype), s], axis=-3)
                 for t, s in zip(time_kv, static_kv))


def dummy_inputs(cfg: PolicyConfig, batch: int = 1):
    s, m = cfg.image_size, cfg.memory_size
    return (jnp.zeros((batch, m, s, s, 3)), jnp.zeros((batch, s, s, 1)), jnp.zeros((batch, 3)),
            jnp.zeros((batch, cfg.predict_size, cfg.action_dim)), jnp.zeros((), jnp.int32))


@functools.partial(jax.jit, static_argnums=0)
def init_params(cfg: PolicyConfig, key: jax.Array) -> dict:
    """Randomly initialised parameters (the bare tree, without the ``"params"`` level); compiled once
    per config, not once per call."""
    return NavDP(cfg).init(key, *dummy_inputs(cfg))["params"]


def random_params(cfg: PolicyConfig, seed: int = 0) -> dict:
    """Random parameters at the scales of the model's initialisers, drawn on the host, for speed
    figures that need weights of the right shapes but not `init_params`' values. That one compiles
    every initialiser (over 4,000 fusions at NavDP size: about 45 s on a 2-core CPU); this takes
    seconds. Plain normals stand in for flax's truncated LeCun normal, same variance. A leaf
    of a kind not listed raises, so a new initialiser in the model is not drawn at a guessed scale."""
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name, shape = path[-1].key, leaf.shape
        if name in ("bias", "in_proj_bias", "mask_token"):
            value = np.zeros(shape)
        elif name == "scale":
            value = np.ones(shape)
        elif name == "gamma":
            value = np.full(shape, 0.1)
        elif name in ("pos_embed", "embedding", "cls_token"):
            value = rng.normal(0.0, 1e-6 if name == "cls_token" else 0.02, shape)
        elif name == "kernel":  # lecun normal over the input dims: (in, out) or (kh, kw, in, out)
            value = rng.normal(0.0, 1.0 / math.sqrt(math.prod(shape[:-1])), shape)
        elif name == "in_proj_weight":  # xavier uniform over (3 dim, dim)
            limit = math.sqrt(6.0 / sum(shape))
            value = rng.uniform(-limit, limit, shape)
        else:
            raise ValueError(f"random_params: no rule for parameter {jax.tree_util.keystr(path)} {shape}")
        return jnp.asarray(value, leaf.dtype)

    return jax.tree_util.tree_map_with_path(draw, param_shapes(cfg))


def param_shapes(cfg: PolicyConfig) -> dict:
    """Shapes/dtypes of the parameter tree, without computing anything."""
    return jax.eval_shape(lambda k: NavDP(cfg).init(k, *dummy_inputs(cfg))["params"], jax.random.key(0))
