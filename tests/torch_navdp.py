"""Independent PyTorch reference of NavDP, rebuilt from torch.nn blocks.

It follows NavDP's own inference structure on purpose (memory repeated per candidate with
repeat_interleave, the full decoder over all B*G rows at every DDPM step, no caching): it is
the parity reference and the "NavDP's PyTorch code" speed baseline for the JAX port.
Inputs are channels-last, as NavDP takes them; every method works in float32.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from diffusers import DDPMScheduler
from torch import nn

from jaxnav.config import PolicyConfig, ViTConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------- DINOv2


class PatchEmbed(nn.Module):
    """Non-overlapping patch convolution -> (B, N, D) tokens."""

    def __init__(self, in_chans: int, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_chans, dim, patch, stride=patch)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection (with bias)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape
        hd = d // self.heads
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, hd).permute(2, 0, 3, 1, 4)
        attn = ((q * hd**-0.5) @ k.transpose(-2, -1)).softmax(dim=-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    """fc1 -> exact GELU -> fc2."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel residual scale."""

    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm ViT block with LayerScale."""

    def __init__(self, vit: ViTConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(vit.width, eps=vit.ln_eps)
        self.attn = Attention(vit.width, vit.heads)
        self.ls1 = LayerScale(vit.width)
        self.norm2 = nn.LayerNorm(vit.width, eps=vit.ln_eps)
        self.mlp = Mlp(vit.width, vit.mlp)
        self.ls2 = LayerScale(vit.width)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2(nn.Module):
    """DINOv2 ViT (S/14 by default): (B, C, H, W) -> last block, final norm, cls dropped."""

    def __init__(self, in_chans: int, cfg_vit: ViTConfig, image_size: int):
        super().__init__()
        d = cfg_vit.width
        self.grid = image_size // cfg_vit.patch
        self.pos_grid = cfg_vit.pos_grid
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg_vit.pos_tokens, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))
        self.patch_embed = PatchEmbed(in_chans, cfg_vit.patch, d)
        self.blocks = nn.ModuleList(Block(cfg_vit) for _ in range(cfg_vit.depth))
        self.norm = nn.LayerNorm(d, eps=cfg_vit.ln_eps)

    def resized_pos_embed(self):
        """(1, 1 + grid^2, D): DINOv2's bicubic resize of the pretrained grid (offset 0.1)."""
        if self.grid == self.pos_grid:
            return self.pos_embed
        m, d = self.pos_grid, self.pos_embed.shape[-1]
        patch = self.pos_embed[:, 1:].float().reshape(1, m, m, d).permute(0, 3, 1, 2)
        scale = (self.grid + 0.1) / m
        patch = F.interpolate(patch, scale_factor=(scale, scale), mode="bicubic", antialias=False)
        if patch.shape[-2:] != (self.grid, self.grid):
            raise ValueError(f"pos_embed resized to {tuple(patch.shape[-2:])}, expected {self.grid}x{self.grid}")
        patch = patch.permute(0, 2, 3, 1).reshape(1, -1, d)
        return torch.cat([self.pos_embed[:, :1], patch], dim=1)

    def forward(self, x):
        x = self.patch_embed(x)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + self.resized_pos_embed()
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)[:, 1:]


# ----------------------------------------------------------------------------- NavDP parts


class LearnablePositionalEncoding(nn.Module):
    """x + the first x.shape[1] rows of a learned table."""

    def __init__(self, length: int, dim: int):
        super().__init__()
        self.position_embedding = nn.Embedding(length, dim)

    def forward(self, x):
        return x + self.position_embedding.weight[: x.shape[1]]


class SinusoidalPosEmb(nn.Module):
    """Diffusion-time embedding: [sin(t f), cos(t f)], f = exp(-i ln(10000) / (half - 1))."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t):
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device) * -(math.log(10000) / (half - 1)))
        emb = t[:, None] * freqs[None, :]
        return torch.cat([emb.sin(), emb.cos()], dim=-1)


class RGBDEncoder(nn.Module):
    """NavDP's RGB-D backbone: two DINOv2s, a 2-layer query former, a projection."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d = cfg.token_dim
        self.rgb_model = DinoV2(3, cfg.vit, cfg.image_size)
        self.depth_model = DinoV2(3, cfg.vit, cfg.image_size)
        self.former_query = LearnablePositionalEncoding(cfg.num_queries, d)
        self.former_pe = LearnablePositionalEncoding(cfg.former_positions, d)
        layer = nn.TransformerDecoderLayer(d, cfg.heads, cfg.former_ff, dropout=0.0, batch_first=True)
        self.former_net = nn.TransformerDecoder(layer, cfg.former_depth)
        self.project_layer = nn.Linear(cfg.vit.width, d)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1), persistent=False)

    def forward(self, images, depths):
        b, m, h, w, _ = images.shape
        rgb = images.permute(0, 1, 4, 2, 3).reshape(b * m, 3, h, w)
        rgb_tokens = self.rgb_model((rgb - self.mean) / self.std).reshape(b, -1, self.project_layer.in_features)
        depth_tokens = self.depth_model(depths.permute(0, 3, 1, 2).repeat(1, 3, 1, 1))
        tokens = self.former_pe(torch.cat([rgb_tokens, depth_tokens], dim=1))
        queries = self.former_query.position_embedding.weight.expand(b, -1, -1)
        return self.project_layer(self.former_net(queries, tokens))


class GoalImageEncoder(nn.Module):
    """A DINOv2 with a wider patch conv under `vit_name`, token mean, projection."""

    def __init__(self, vit_name: str, in_chans: int, cfg: PolicyConfig):
        super().__init__()
        self.vit_name = vit_name
        setattr(self, vit_name, DinoV2(in_chans, cfg.vit, cfg.image_size))
        self.project_layer = nn.Linear(cfg.vit.width, cfg.token_dim)

    def forward(self, x):
        """x: (B, H, W, C) channels-last, not normalised."""
        tokens = getattr(self, self.vit_name)(x.permute(0, 3, 1, 2))
        return self.project_layer(tokens.mean(dim=1))


# ----------------------------------------------------------------------------- the policy


class NavDPTorch(nn.Module):
    """NavDP policy with NavDP's state_dict layout and naive inference."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        d, p = cfg.token_dim, cfg.predict_size
        self.rgbd_encoder = RGBDEncoder(cfg)
        self.point_encoder = nn.Linear(3, d)
        if cfg.pixel_goal:
            self.pixel_encoder = GoalImageEncoder("pixelgoal_encoder", 4, cfg)
        if cfg.image_goal:
            self.image_encoder = GoalImageEncoder("imagegoal_encoder", 6, cfg)
        self.decoder_layer = nn.TransformerDecoderLayer(
            d, cfg.heads, cfg.decoder_ff, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(self.decoder_layer, cfg.decoder_depth)
        self.input_embed = nn.Linear(cfg.action_dim, d)
        self.time_emb = SinusoidalPosEmb(d)
        self.cond_pos_embed = LearnablePositionalEncoding(cfg.cond_len, d)
        self.out_pos_embed = LearnablePositionalEncoding(p, d)
        self.layernorm = nn.LayerNorm(d)
        self.action_head = nn.Linear(d, cfg.action_dim)
        self.critic_head = nn.Linear(d, 1)
        causal = torch.full((p, p), float("-inf")).triu(1)
        critic_mask = torch.zeros(p, cfg.cond_len)
        critic_mask[:, :4] = float("-inf")
        self.register_buffer("tgt_mask", causal, persistent=False)
        self.register_buffer("cond_critic_mask", critic_mask, persistent=False)
        with torch.device("cpu"):
            self.scheduler = DDPMScheduler(
                num_train_timesteps=cfg.diffusion_steps,
                beta_schedule="squaredcos_cap_v2",
                clip_sample=True,
                prediction_type="epsilon",
            )
            self.scheduler.set_timesteps(cfg.diffusion_steps)

    @property
    def device(self):
        return self.point_encoder.weight.device

    def _as(self, x):
        return torch.as_tensor(x, dtype=torch.float32, device=self.device)

    # -- networks

    def encode_memory(self, images, depths):
        """images (B, M, H, W, 3) in [0, 1], depths (B, H, W, 1) metres -> (B, Q, d)."""
        return self.rgbd_encoder(self._as(images), self._as(depths))

    def predict_noise(self, x, t, goal_embed, memory):
        """x (N, P, 3), t int or (N,), goal_embed (N, d), memory (N, Q, d) -> eps (N, P, 3)."""
        n = x.shape[0]
        t = torch.as_tensor(t, device=x.device).reshape(-1).expand(n)
        goal = goal_embed[:, None]
        cond = torch.cat([self.time_emb(t)[:, None], goal, goal, goal, memory], dim=1)
        tgt = self.out_pos_embed(self.input_embed(x))
        out = self.decoder(tgt, self.cond_pos_embed(cond), tgt_mask=self.tgt_mask)
        return self.action_head(self.layernorm(out))

    def predict_critic(self, x, memory):
        """x (N, P, 3), memory (N, Q, d) -> (N,); the 4 leading cond tokens are masked zeros."""
        cond = torch.cat([memory.new_zeros(memory.shape[0], 4, memory.shape[2]), memory], dim=1)
        tgt = self.out_pos_embed(self.input_embed(x))
        out = self.decoder(tgt, self.cond_pos_embed(cond), memory_mask=self.cond_critic_mask)
        return self.critic_head(self.layernorm(out).mean(dim=1))[:, 0]

    # -- DDPM

    def step_std(self, t) -> torch.Tensor:
        """std_t of the fixed_small DDPM posterior (0 at t = 0)."""
        t = int(t)
        return self.scheduler._get_variance(t) ** 0.5 if t > 0 else torch.tensor(0.0)

    def ddpm_step(self, eps, t, x, z):
        """diffusers' DDPMScheduler.step with explicit unit noise z (unused at t = 0)."""
        s, t = self.scheduler, int(t)
        prev_t = s.previous_timestep(t)
        a_t = s.alphas_cumprod[t]
        a_prev = s.alphas_cumprod[prev_t] if prev_t >= 0 else s.one
        beta_t, beta_prev = 1 - a_t, 1 - a_prev
        alpha_t = a_t / a_prev
        clip = s.config.clip_sample_range
        x0 = ((x - beta_t**0.5 * eps) / a_t**0.5).clamp(-clip, clip)
        mean = (a_prev**0.5 * (1 - alpha_t)) / beta_t * x0 + alpha_t**0.5 * beta_prev / beta_t * x
        return mean + self.step_std(t) * z if t > 0 else mean

    def sample_chain(self, goal_embed, memory, init_noise, step_noise):
        """Reverse DDPM over t = T-1..0; step_noise[i] is the z of the i-th step."""
        x = init_noise
        for i, t in enumerate(self.scheduler.timesteps):
            eps = self.predict_noise(x, t.unsqueeze(0), goal_embed, memory)
            x = self.ddpm_step(eps, t, x, step_noise[i])
        return x

    def _noise(self, b, init_noise, step_noise):
        """The given noise as float32 on the model's device, or fresh N(0, I) with G = num_samples."""
        g, p, a = self.cfg.num_samples, self.cfg.predict_size, self.cfg.action_dim
        if init_noise is None:
            init_noise = torch.randn(b, g, p, a, device=self.device)
        if step_noise is None:
            step_noise = torch.randn(len(self.scheduler.timesteps), *init_noise.shape, device=self.device)
        return self._as(init_noise), self._as(step_noise)

    def _candidates(self, goal_embed, memory, init_noise, step_noise):
        """Run the chain per candidate (row b*G+g) -> (trajectories (B,G,P,3), critic (B,G))."""
        init_noise, step_noise = self._noise(memory.shape[0], init_noise, step_noise)
        b, g, p, a = init_noise.shape
        memory = memory.repeat_interleave(g, dim=0)
        goal_embed = goal_embed.repeat_interleave(g, dim=0)
        init_noise, step_noise = init_noise.reshape(b * g, p, a), step_noise.reshape(-1, b * g, p, a)
        x = self.sample_chain(goal_embed, memory, init_noise, step_noise)
        critic = self.predict_critic(x, memory).reshape(b, g)
        return torch.cumsum(x / 4.0, dim=1).reshape(b, g, p, a), critic

    def _goal_actions(self, goal_embed, memory, init_noise, step_noise):
        """Candidates whose final (x, y) is nearer than 0.5 m keep only channel 2."""
        traj, critic = self._candidates(goal_embed, memory, init_noise, step_noise)
        short = traj[:, :, -1, :2].norm(dim=-1) < 0.5
        keep_z = torch.tensor([0.0, 0.0, 1.0], device=traj.device)
        return torch.where(short[..., None, None], traj * keep_z, traj), critic

    # -- NavDP's entry points

    @torch.no_grad()
    def predict_pointgoal_action(self, goal, images, depths, init_noise=None, step_noise=None):
        """goal (B, 3) = (x, y, 1) -> (trajectories (B, G, P, 3), critic (B, G))."""
        memory = self.encode_memory(images, depths)
        return self._goal_actions(self.point_encoder(self._as(goal)), memory, init_noise, step_noise)

    @torch.no_grad()
    def predict_imagegoal_action(self, goal_image, images, depths, init_noise=None, step_noise=None):
        """goal_image (B, H, W, 3) in [0, 1]; encoder input [goal RGB, current RGB]."""
        images = self._as(images)
        memory = self.encode_memory(images, depths)
        goal_embed = self.image_encoder(torch.cat([self._as(goal_image), images[:, -1]], dim=-1))
        return self._goal_actions(goal_embed, memory, init_noise, step_noise)

    @torch.no_grad()
    def predict_pixelgoal_action(self, goal_mask, images, depths, init_noise=None, step_noise=None):
        """goal_mask (B, H, W, 1); encoder input [mask, current RGB]."""
        images = self._as(images)
        memory = self.encode_memory(images, depths)
        goal_embed = self.pixel_encoder(torch.cat([self._as(goal_mask), images[:, -1]], dim=-1))
        return self._goal_actions(goal_embed, memory, init_noise, step_noise)

    @torch.no_grad()
    def predict_nogoal_action(self, images, depths, init_noise=None, step_noise=None):
        """Zero goal tokens; candidates ending nearer than 1 m get critic - 10."""
        memory = self.encode_memory(images, depths)
        goal_embed = memory.new_zeros(memory.shape[0], memory.shape[2])
        traj, critic = self._candidates(goal_embed, memory, init_noise, step_noise)
        return traj, torch.where(traj[:, :, -1, :2].norm(dim=-1) < 1.0, critic - 10.0, critic)


# ----------------------------------------------------------------------------- weights


def _init_value(module: nn.Module, name: str, p: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """A realistic random value for parameter `name` of `module` (drawn on CPU)."""
    shape = p.shape
    if isinstance(module, nn.LayerNorm):
        return (1.0 if name == "weight" else 0.0) + 0.1 * torch.randn(shape, generator=gen)
    if name == "gamma":
        return torch.empty(shape).uniform_(0.1, 1.0, generator=gen)
    if name.endswith("bias"):
        return 0.1 * torch.randn(shape, generator=gen)
    std = 0.2 if isinstance(module, (nn.Embedding, DinoV2)) else shape[1:].numel() ** -0.5
    return nn.init.trunc_normal_(torch.empty(shape), std=std, a=-2 * std, b=2 * std, generator=gen)


def random_init_(model: nn.Module, seed: int = 0) -> nn.Module:
    """Deterministic non-trivial init: fan-in weights, nonzero biases, non-identity norms."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            for name, p in module.named_parameters(recurse=False):
                p.copy_(_init_value(module, name, p, gen))
    return model


def nav_dp_load(model: nn.Module, path):
    """NavDP's loader: a flat state_dict, strict=False; returns (missing, unexpected) keys."""
    return model.load_state_dict(torch.load(path, map_location="cpu"), strict=False)
