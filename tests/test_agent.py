"""NavDP agent preprocessing against OpenCV, the frame queue, the stop rule, and a jitted agent step."""
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import agent, sampler
from jaxnav.agent import Agent, AgentConfig
from jaxnav.config import tiny
from jaxnav.model.navdp import init_params

S = 224


def cv2_resize_pad(img, interpolation=cv2.INTER_LINEAR, size=S):
    """NavDP's OpenCV pipeline: scale the long side to ``size``, pad (S - h) // 2 each side, stretch to S x S."""
    prop = size / max(img.shape[:2])
    small = cv2.resize(img, (-1, -1), fx=prop, fy=prop, interpolation=interpolation)
    small = small.reshape(small.shape[:2] + img.shape[2:])
    ph, pw = ((size - n) // 2 for n in small.shape[:2])
    padded = np.pad(small, [(ph, ph), (pw, pw)] + [(0, 0)] * (img.ndim - 2))
    return cv2.resize(padded, (size, size)).reshape((size, size) + img.shape[2:])


@pytest.mark.parametrize("hw", [(360, 640), (640, 359), (45, 80)])
def test_resize_pad_matches_cv2(hw):
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, hw + (3,)).astype(np.float32)
    np.testing.assert_allclose(agent.resize_pad(jnp.asarray(img), S), cv2_resize_pad(img), atol=1e-4, rtol=0)
    u8 = rng.integers(0, 256, hw + (3,), dtype=np.uint8)
    np.testing.assert_array_equal(agent.resize_pad(jnp.asarray(u8), S), cv2_resize_pad(u8))
    np.testing.assert_array_equal(agent.resize_pad(jnp.asarray(u8), S, "nearest"),
                                  cv2_resize_pad(u8, cv2.INTER_NEAREST))


def test_process_rgb_resizes_pads_and_scales():
    rgb = np.random.default_rng(1).integers(0, 256, (2, 360, 640, 3), dtype=np.uint8)
    out = np.asarray(agent.process_rgb(rgb))
    assert out.shape == (2, S, S, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out[0], cv2_resize_pad(rgb[0]) / 255.0, atol=1e-7, rtol=0)
    assert not out[:, :49].any() and not out[:, 175:].any() and out[:, 49].all(axis=-1).any()
    float_in = agent.process_rgb(rgb[1].astype(np.float32))
    np.testing.assert_allclose(float_in, out[1], atol=4e-3)  # uint8 output is rounded: within one grey level


def test_depth_blends_before_range_zeroing():
    depth = np.full((360, 640), 4.0, np.float32)
    depth[:, [300, 304]] = 6.0  # 6 m columns among 4 m pixels
    depth[100:110, 100:110] = np.inf
    out = np.asarray(agent.process_depth(depth[..., None]))[..., 0]
    ref = cv2_resize_pad(np.where(np.isinf(depth), 0.0, depth).astype(np.float32))
    ref[(ref > 5.0) | (ref < 0.1)] = 0.0
    np.testing.assert_allclose(out, ref, atol=1e-5, rtol=0)
    stripe = out[60:160, 100:110]  # output columns over the 6 m columns (input 285-315)
    assert np.any((stripe > 4.01) & (stripe <= 5.0)), "a blend of 4 m and 6 m under 5 m survives"
    assert np.any(stripe == 0.0), "blends above 5 m are zeroed"
    assert stripe.min() == 0.0 and not np.any((stripe > 0) & (stripe < 4.0)), "6 m was not zeroed first"
    nan = depth.copy()
    nan[200, 200] = np.nan
    assert np.isfinite(np.asarray(agent.process_depth(nan))).all()
    assert agent.process_depth(np.stack([depth, depth])).shape == (2, S, S, 1)


def test_clip_goal():
    np.testing.assert_array_equal(agent.clip_goal(jnp.asarray([[-3.0, 12.0], [4.0, -2.0]])),
                                  [[0.0, 10.0, 1.0], [4.0, -2.0, 1.0]])
    np.testing.assert_array_equal(agent.clip_goal(jnp.asarray([[15.0, -20.0, 1.0]])), [[10.0, -10.0, 1.0]])


def test_queue_fills_from_the_back_and_resets():
    cfg = AgentConfig(image_size=4, memory_size=8)
    frames = jax.random.uniform(jax.random.key(0), (11, 2, 4, 4, 3)) + 0.1
    state, push = agent.init_state(2, cfg), jax.jit(agent.push)
    for f in frames[:3]:
        state = push(state, f)
    assert not state.frames[:, :5].any()
    np.testing.assert_array_equal(state.frames[:, 5:], jnp.moveaxis(frames[:3], 0, 1))
    for f in frames[3:10]:
        state = push(state, f)
    np.testing.assert_array_equal(state.frames, jnp.moveaxis(frames[2:10], 0, 1))
    state = agent.push(state, frames[10], reset_mask=jnp.asarray([True, False]))
    assert not state.frames[0, :7].any()
    np.testing.assert_array_equal(state.frames[0, 7], frames[10, 0])
    np.testing.assert_array_equal(state.frames[1], jnp.concatenate([frames[3:10, 1], frames[10:, 1]]))


def navdp_mask(u, v, width, height):
    """NavDP's pixel-goal panel (first match wins: left, top, right, bottom band, else the box), via cv2."""
    panel = np.zeros((height, width, 3), np.uint8)
    if u - 10 <= 0:
        panel[:, :10] = 255
    elif v - 10 <= 0:
        panel[:10] = 255
    elif u + 10 >= width:
        panel[:, width - 10:] = 255
    elif v + 10 >= height:
        panel[height - 10:] = 255
    else:
        panel[v - 10:v + 10, u - 10:u + 10] = 255
    return (cv2_resize_pad(panel, cv2.INTER_NEAREST).astype(np.float32) / 255.0).mean(-1, keepdims=True)


@pytest.mark.parametrize("wh", [(640, 360), (640, 358)])
def test_pixel_goal_mask(wh):
    width, height = wh
    goals = [(320, 180), (5, 100), (300, 3), (635, 200), (300, height - 2), (3, 3), (11, 11)]
    u, v = (jnp.asarray(c) for c in zip(*goals))
    masks = np.asarray(agent.pixel_goal_mask(u, v, width, height))
    assert masks.shape == (len(goals), S, S, 1)
    for mask, (gu, gv) in zip(masks, goals):
        np.testing.assert_allclose(mask, navdp_mask(gu, gv, width, height), atol=2e-7, rtol=0)
    if height == 360:
        assert np.isclose(masks[0].sum(), 49)  # 20 px -> 7 px at 0.35
        assert masks[1, 49:175, :4].all() and np.isclose(masks[1].sum(), 4 * 126)  # left band, 10 px -> 4 px


def test_stop_rule_both_branches():
    traj = jnp.zeros((2, 4, 24, 3)).at[..., 2].set(0.5)
    traj = traj.at[:, :, :, 0].set(jnp.arange(4.0)[None, :, None] + 1)
    traj = traj.at[:, 0, :, 1].set(1.0).at[:, 1, :, 1].set(-5.0).at[:, 2:, :, 1].set(3.0)
    critic = jnp.asarray([[-1.0, -2.0, -9.0, -9.0], [-3.5, -4.0, -9.0, -9.0]])
    best, stop_rule = jnp.argmax(critic, axis=-1), jax.jit(agent.stop_rule, static_argnames="top_k")
    np.testing.assert_array_equal(stop_rule(traj, critic, best, -3.0), traj[jnp.arange(2), best])
    stopped = stop_rule(traj, critic, best, 0.0)
    np.testing.assert_array_equal(stopped[..., 0], 0.0)
    np.testing.assert_array_equal(stopped[..., 1], -1.0)  # mean y of both envs' two best candidates < 0
    np.testing.assert_array_equal(stopped[..., 2], 0.5)
    np.testing.assert_array_equal(stop_rule(traj, critic, best, 0.0, top_k=1)[..., 1], 1.0)


def test_stop_rule_with_one_candidate():
    traj = jnp.ones((2, 1, 4, 3)).at[1, ..., 1].set(-1.0)
    stopped = agent.stop_rule(traj, jnp.full((2, 1), -5.0), jnp.zeros(2, jnp.int32), -3.0)
    np.testing.assert_array_equal(stopped[..., 1], 0.0)  # the mean y over both envs' only candidates


def test_stop_rule_per_env_ignores_the_other_envs():
    traj = jnp.zeros((2, 4, 24, 3)).at[..., 0].set(1.0)
    traj = traj.at[0, :, :, 1].set(0.5).at[1, :, :, 1].set(-0.1)
    critic = jnp.asarray([[5.0, 4.0, 3.0, 2.0], [-9.0, -9.0, -9.0, -9.0]])
    best = jnp.argmax(critic, axis=-1)
    out = jax.jit(agent.stop_rule_per_env, static_argnames="top_k")(traj, critic, best, -3.0)
    np.testing.assert_array_equal(out[0], traj[0, 0])  # env 0's best is above the threshold
    np.testing.assert_array_equal(out[1, :, :2], jnp.asarray([0.0, -1.0]) * jnp.ones((24, 2)))  # its own side
    np.testing.assert_array_equal(agent.stop_rule(traj, critic, best, -3.0), traj[jnp.arange(2), best])


def test_agent_step_on_tiny_policy():
    cfg = tiny()
    params = init_params(cfg, jax.random.key(0))
    bot = Agent(AgentConfig.for_policy(cfg))
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (2, 45, 80, 3), dtype=np.uint8)
    depth = rng.uniform(0.0, 6.0, (2, 45, 80)).astype(np.float32)
    depth[:, 0, 0] = np.inf
    goal = np.asarray([[3.0, -1.0], [12.0, 4.0]], np.float32)
    state, chosen, out = bot.step(params, cfg, bot.init_state(2), rgb, depth, goal, jax.random.key(1))
    assert state.frames.shape == (2, cfg.memory_size, 28, 28, 3) and not state.frames[:, 0].any()
    np.testing.assert_allclose(state.frames[:, -1], agent.process_rgb(rgb, bot.config), atol=1e-7)
    assert chosen.shape == (2, cfg.predict_size, 3) and out.critic.shape == (2, cfg.num_samples)
    assert np.isfinite(chosen).all()
    np.testing.assert_array_equal(chosen, agent.stop_rule(out.trajectories, out.critic, out.best, -3.0))
    state, _, _ = bot.step(params, cfg, state, rgb[::-1], depth, goal, jax.random.key(2))
    np.testing.assert_allclose(state.frames[:, 0], agent.process_rgb(rgb, bot.config), atol=1e-7)
    with pytest.raises(ValueError, match=r"\(224, 8\) must match the PolicyConfig's \(28, 2\)"):
        Agent().step(params, cfg, state, rgb, depth, goal, jax.random.key(1))
    bad_goal = goal.copy()
    bad_goal[1, 0] = np.nan
    with pytest.raises(ValueError, match=r"goal holds NaN or inf at batch rows \[1\]"):
        bot.step(params, cfg, state, rgb, depth, bad_goal, jax.random.key(3))
    bad_rgb = rgb.astype(np.float32)
    bad_rgb[0, 3, 4, 1] = np.inf
    with pytest.raises(ValueError, match=r"rgb holds NaN or inf at batch rows \[0\]"):
        bot.step(params, cfg, state, bad_rgb, depth, goal, jax.random.key(3))


def test_check_finite_names_the_array_and_its_rows():
    ok = np.zeros((12, 3), np.float32)
    sampler.check_finite(goal=ok, rgb=np.zeros((12, 4, 4, 3), np.uint8))  # integers are always finite
    bad = ok.copy()
    bad[[0, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11], 1] = np.nan
    with pytest.raises(ValueError, match=r"^goal holds NaN or inf at batch rows \[0, 2, 3, 4, 5, 6, 7, 8, 9, 10\] and 1 more$"):
        sampler.check_finite(images=ok, goal=bad)
