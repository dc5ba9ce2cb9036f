"""Parity of the Flax policy and sampler with the independent PyTorch reference (float32).

Weights are random (``torch_navdp.random_init_``) and converted with the checkpoint port's
table, so these tests also pin the port's mapping. Tolerances: trajectories 1e-4 m max abs,
critic 1e-5 relative (max abs error over max |critic|), tokens and noise predictions 1e-4.
"""
import numpy as np
import pytest
import torch
import jax
import jax.numpy as jnp

import torch_navdp
from checkpoints_port.mapping import torch_to_flax
from jaxnav import sampler
from jaxnav.config import navdp, tiny


def make_pair(cfg, seed=0):
    ref = torch_navdp.random_init_(torch_navdp.NavDPTorch(cfg), seed).eval()
    params, _ = torch_to_flax({k: v.detach().numpy() for k, v in ref.state_dict().items()})
    return ref, jax.tree.map(jnp.asarray, params)


def make_inputs(cfg, b, g, seed=0):
    rng = np.random.default_rng(seed)
    s, f = cfg.image_size, np.float32
    return dict(
        images=rng.uniform(size=(b, cfg.memory_size, s, s, 3)).astype(f),
        depths=rng.uniform(0.0, 5.0, size=(b, s, s, 1)).astype(f),
        goal=np.concatenate([rng.uniform(-4, 4, size=(b, 2)), np.ones((b, 1))], axis=1).astype(f),
        init_noise=rng.normal(size=(b, g, cfg.predict_size, 3)).astype(f),
        step_noise=rng.normal(size=(cfg.diffusion_steps, b, g, cfg.predict_size, 3)).astype(f),
    )


def torch_eps_per_step(ref, goal_embed, memory, init, steps):
    """Reference chain run step by step, NavDP-style (memory repeated per candidate)."""
    b, g = init.shape[:2]
    mem = torch.repeat_interleave(memory, g, dim=0)
    goal = torch.repeat_interleave(goal_embed, g, dim=0)
    x = torch.from_numpy(init).reshape(b * g, *init.shape[2:])
    out = []
    for i, t in enumerate(ref.scheduler.timesteps):
        eps = ref.predict_noise(x, t.unsqueeze(0), goal, mem)
        out.append(eps.reshape(b, g, *eps.shape[1:]).numpy())
        x = ref.ddpm_step(eps, t, x, torch.from_numpy(steps[i]).reshape(x.shape))
    return np.stack(out, axis=2)


def rel_err(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b)))


def check_pointgoal(cfg, b, g):
    ref, params = make_pair(cfg)
    x = make_inputs(cfg, b, g)
    with torch.no_grad():
        memory = ref.encode_memory(x["images"], x["depths"])
        goal_embed = ref.point_encoder(torch.from_numpy(x["goal"]))
        eps_ref = torch_eps_per_step(ref, goal_embed, memory, x["init_noise"], x["step_noise"])
        traj_ref, critic_ref = ref.predict_pointgoal_action(x["goal"], x["images"], x["depths"],
                                                            x["init_noise"], x["step_noise"])
    obs = sampler.Observation(jnp.asarray(x["images"]), jnp.asarray(x["depths"]), jnp.asarray(x["goal"]))
    out = sampler.sample(params, cfg, obs, sampler.Noise(jnp.asarray(x["init_noise"]), jnp.asarray(x["step_noise"])))
    np.testing.assert_allclose(out.memory, memory.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(out.goal_embed, goal_embed.numpy(), atol=1e-5, rtol=0)
    np.testing.assert_allclose(out.chain.eps, eps_ref, atol=1e-4, rtol=0)
    assert np.max(np.abs(np.asarray(out.trajectories) - traj_ref.numpy())) <= 1e-4
    assert rel_err(out.critic, critic_ref.numpy()) <= 1e-5


def test_pointgoal_parity_tiny():
    check_pointgoal(tiny(), b=2, g=4)


@pytest.mark.fullsize
def test_pointgoal_parity_navdp_size():
    check_pointgoal(navdp(), b=2, g=4)


@pytest.mark.parametrize("task", ["nogoal", "imagegoal", "pixelgoal"])
def test_other_tasks_parity_tiny(task):
    cfg = tiny()
    ref, params = make_pair(cfg, seed=1)
    x = make_inputs(cfg, 2, 3, seed=1)
    rng = np.random.default_rng(2)
    s = cfg.image_size
    goal = {"nogoal": None,
            "imagegoal": rng.uniform(size=(2, s, s, 3)).astype(np.float32),
            "pixelgoal": (rng.uniform(size=(2, s, s, 1)) > 0.8).astype(np.float32)}[task]
    noise = (x["init_noise"], x["step_noise"])
    with torch.no_grad():
        if task == "nogoal":
            traj_ref, critic_ref = ref.predict_nogoal_action(x["images"], x["depths"], *noise)
        else:
            fn = getattr(ref, f"predict_{task}_action")
            traj_ref, critic_ref = fn(goal, x["images"], x["depths"], *noise)
    obs = sampler.Observation(jnp.asarray(x["images"]), jnp.asarray(x["depths"]),
                              None if goal is None else jnp.asarray(goal))
    out = sampler.sample(params, cfg, obs, sampler.Noise(*map(jnp.asarray, noise)), task=task)
    assert np.max(np.abs(np.asarray(out.trajectories) - traj_ref.numpy())) <= 1e-4
    assert rel_err(out.critic, critic_ref.numpy()) <= 1e-5


def test_pos_embed_resize_matches_torch():
    from jaxnav.model.dinov2 import resize_pos_embed
    cfg = navdp()
    vit = torch_navdp.DinoV2(3, cfg.vit, cfg.image_size)
    torch.nn.init.normal_(vit.pos_embed, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = vit.resized_pos_embed().numpy()
    got = resize_pos_embed(jnp.asarray(vit.pos_embed.detach().numpy()), cfg.grid)
    # unit-variance table: 16-tap float32 sums in another order differ by up to ~5e-6 (seen on
    # unseeded tables), far below what a wrong tap or weight gives (1e-2 and more)
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)
