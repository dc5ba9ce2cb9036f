"""Tests of the PyTorch NavDP reference (tests/torch_navdp.py)."""
from pathlib import Path

import pytest
import torch

import torch_navdp as tn
from jaxnav.config import navdp, tiny

TSV = Path("/work/shared/navdp/state_dict_shapes.tsv")
B, G = 2, 3


@pytest.fixture(scope="module")
def model():
    return tn.random_init_(tn.NavDPTorch(tiny()), seed=0).eval()


@pytest.fixture(scope="module")
def obs(model):
    cfg, gen = model.cfg, torch.Generator().manual_seed(1)
    s = cfg.image_size
    images = torch.rand(B, cfg.memory_size, s, s, 3, generator=gen)
    depths = 5 * torch.rand(B, s, s, 1, generator=gen)
    return images, depths


def _noise(model, seed, b=B, g=G):
    cfg, gen = model.cfg, torch.Generator().manual_seed(seed)
    init = torch.randn(b, g, cfg.predict_size, 3, generator=gen)
    steps = torch.randn(cfg.diffusion_steps, b, g, cfg.predict_size, 3, generator=gen)
    return init, steps


@pytest.mark.fullsize
def test_state_dict_matches_navdp_checkpoint():
    rows = [ln.split("\t") for ln in TSV.read_text().strip().splitlines()[1:]]
    expected = [(k, tuple(int(v) for v in s.strip("()").split(",") if v.strip())) for k, s in rows]
    with torch.device("meta"):
        m = tn.NavDPTorch(navdp())
    got = [(k, tuple(v.shape)) for k, v in m.state_dict().items()]
    assert got == expected
    assert sum(v.numel() for v in m.state_dict().values()) == 135_722_756


def test_pos_embed_resize(model):
    vit = model.rgbd_encoder.rgb_model
    table = vit.resized_pos_embed()
    assert table.shape == (1, 1 + model.cfg.tokens_per_frame, model.cfg.token_dim)
    assert torch.equal(table[:, 0], vit.pos_embed[:, 0])


def test_random_init_deterministic_and_nontrivial(model):
    other = tn.random_init_(tn.NavDPTorch(tiny()), seed=0)
    for (k, v), (k2, v2) in zip(model.state_dict().items(), other.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    for k, v in model.state_dict().items():
        assert not torch.any(v == 0), k
    ln = model.decoder.layers[0].norm1.weight
    assert not torch.allclose(ln, torch.ones_like(ln))


def test_ddpm_std_matches_architecture(model):
    doc = [0.987399, 0.830970, 0.687273, 0.578098, 0.487794, 0.406521, 0.327271, 0.243172, 0.144219, 0.0]
    assert model.scheduler.timesteps.tolist() == list(range(9, -1, -1))
    got = [float(model.step_std(t)) for t in model.scheduler.timesteps]
    assert got == pytest.approx(doc, abs=1e-5)


def test_explicit_noise_step_equals_diffusers(model):
    gen = torch.Generator().manual_seed(2)
    for t in model.scheduler.timesteps:
        x, eps = torch.randn(2, 6, 24, 3, generator=gen)
        seed = int(t) + 100
        want = model.scheduler.step(eps, t, x, generator=torch.Generator().manual_seed(seed)).prev_sample
        z = torch.randn(x.shape, generator=torch.Generator().manual_seed(seed))
        torch.testing.assert_close(model.ddpm_step(eps, t, x, z), want, rtol=0, atol=0)


def test_pointgoal_shapes_and_determinism(model, obs):
    goal = torch.tensor([[2.0, 1.0, 1.0], [0.5, -3.0, 1.0]])
    noise = _noise(model, 3)
    traj, critic = model.predict_pointgoal_action(goal, *obs, *noise)
    assert traj.shape == (B, G, model.cfg.predict_size, 3) and critic.shape == (B, G)
    assert torch.isfinite(traj).all() and torch.isfinite(critic).all()
    traj2, critic2 = model.predict_pointgoal_action(goal, *obs, *noise)
    assert torch.equal(traj, traj2) and torch.equal(critic, critic2)
    traj3, _ = model.predict_pointgoal_action(goal, *obs, *_noise(model, 4))
    assert not torch.allclose(traj, traj3)


def test_candidate_rows_are_repeat_interleaved(model, obs):
    """Candidate g of observation b equals a lone run of that observation with its noise."""
    goal = torch.tensor([[2.0, 1.0, 1.0], [0.5, -3.0, 1.0]])
    init, steps = _noise(model, 5)
    traj, critic = model.predict_pointgoal_action(goal, *obs, init, steps)
    one = model.predict_pointgoal_action(goal[1:], obs[0][1:], obs[1][1:], init[1:, 2:], steps[:, 1:, 2:])
    torch.testing.assert_close(one[0][0, 0], traj[1, 2], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(one[1][0, 0], critic[1, 2], rtol=1e-5, atol=1e-5)


def _fixed_actions(model):
    """Final actions: candidate 0 ends near the origin, candidate 1 at 0.75 m, 2 far away."""
    p = model.cfg.predict_size
    scale = torch.tensor([0.01, 0.75, 3.0])[:, None, None] * 4.0 / p
    a = scale * torch.ones(G, p, 3) * torch.tensor([1.0, 0.0, 0.5])
    return a.repeat(B, 1, 1)


def test_short_trajectory_rule(model, obs, monkeypatch):
    actions = _fixed_actions(model)
    monkeypatch.setattr(model, "sample_chain", lambda *args: actions)
    goal = torch.tensor([[2.0, 1.0, 1.0], [0.5, -3.0, 1.0]])
    traj, _ = model.predict_pointgoal_action(goal, *obs, *_noise(model, 6))
    full = torch.cumsum(actions / 4.0, dim=1).reshape(B, G, -1, 3)
    assert torch.all(traj[:, 0, :, :2] == 0)
    torch.testing.assert_close(traj[:, 0, :, 2], full[:, 0, :, 2])
    torch.testing.assert_close(traj[:, 1:], full[:, 1:])


def test_nogoal_rule(model, obs, monkeypatch):
    actions = _fixed_actions(model)
    monkeypatch.setattr(model, "sample_chain", lambda *args: actions)
    traj, critic = model.predict_nogoal_action(*obs, *_noise(model, 7))
    torch.testing.assert_close(traj, torch.cumsum(actions / 4.0, dim=1).reshape(B, G, -1, 3))
    memory = model.encode_memory(*obs).repeat_interleave(G, dim=0)
    raw = model.predict_critic(actions, memory).reshape(B, G)
    torch.testing.assert_close(critic, raw - torch.tensor([10.0, 10.0, 0.0]))


def test_critic_ignores_goal(model, obs, monkeypatch):
    actions = _fixed_actions(model)
    monkeypatch.setattr(model, "sample_chain", lambda *args: actions)
    noise = _noise(model, 8)
    s = model.cfg.image_size
    critics = [
        model.predict_pointgoal_action(torch.tensor([[1.0, 0.0, 1.0]] * B), *obs, *noise)[1],
        model.predict_pointgoal_action(torch.tensor([[9.0, -5.0, 1.0]] * B), *obs, *noise)[1],
        model.predict_imagegoal_action(torch.rand(B, s, s, 3), *obs, *noise)[1],
        model.predict_pixelgoal_action(torch.rand(B, s, s, 1), *obs, *noise)[1],
    ]
    for c in critics[1:]:
        torch.testing.assert_close(c, critics[0])


def test_critic_masks_leading_tokens(model, obs):
    """Masking the 4 leading cond tokens equals dropping them."""
    memory = model.encode_memory(*obs)
    x = torch.randn(B, model.cfg.predict_size, 3, generator=torch.Generator().manual_seed(9))
    cond = memory + model.cond_pos_embed.position_embedding.weight[4:]
    out = model.decoder(model.out_pos_embed(model.input_embed(x)), cond)
    want = model.critic_head(model.layernorm(out).mean(dim=1))[:, 0]
    torch.testing.assert_close(model.predict_critic(x, memory), want, rtol=1e-5, atol=1e-5)


def test_noise_prediction_is_causal(model, obs):
    cfg, gen = model.cfg, torch.Generator().manual_seed(10)
    memory = model.encode_memory(*obs)
    goal = model.point_encoder(torch.tensor([[2.0, 1.0, 1.0], [0.5, -3.0, 1.0]]))
    x = torch.randn(B, cfg.predict_size, 3, generator=gen)
    i = 10
    x2 = x.clone()
    x2[:, i + 1 :] = torch.randn(B, cfg.predict_size - i - 1, 3, generator=gen)
    with torch.no_grad():
        out = model.predict_noise(x, 5, goal, memory)
        out2 = model.predict_noise(x2, torch.tensor([5, 5]), goal, memory)
    torch.testing.assert_close(out[:, : i + 1], out2[:, : i + 1], rtol=1e-5, atol=1e-6)
    assert (out[:, i + 1 :] - out2[:, i + 1 :]).abs().amax(dim=-1).min() > 1e-4


def test_timestep_changes_noise_prediction(model, obs):
    memory = model.encode_memory(*obs)
    goal = torch.zeros(B, model.cfg.token_dim)
    x = torch.randn(B, model.cfg.predict_size, 3, generator=torch.Generator().manual_seed(11))
    with torch.no_grad():
        late, early = model.predict_noise(x, 9, goal, memory), model.predict_noise(x, 0, goal, memory)
    assert not torch.allclose(late, early)


def test_nav_dp_load_roundtrip(model, tmp_path):
    path = tmp_path / "navdp.ckpt"
    torch.save(model.state_dict(), path)
    fresh = tn.NavDPTorch(tiny())
    result = tn.nav_dp_load(fresh, path)
    assert result.missing_keys == [] and result.unexpected_keys == []
    for (k, v), v2 in zip(model.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(v, v2), k
