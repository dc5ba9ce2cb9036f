import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import reward as R
from mjx_envs.task import goal_in_robot_frame, robot_frame

CFG = R.RewardConfig()
NX, NY = CFG.grid_shape
EMPTY = jnp.zeros((NX, NY), bool)


def terms_of(traj, goal, occ=EMPTY, infl=EMPTY):
    t = R.reward_terms(jnp.asarray(traj, jnp.float32)[None], jnp.asarray(goal), occ, infl, CFG)
    return {k: float(v[0]) for k, v in t.items()}


def straight(step=0.25):
    h = np.arange(1, 25)
    return np.stack([step * h, np.zeros(24)], axis=-1)


def test_grid_shape():
    assert CFG.grid_shape == (128, 128)


@pytest.mark.parametrize(
    "goal, success, progress, distance",
    [
        ((6.0, 0.0), 10.0, 3 * 6.0, 0.0),
        ((6.2, 0.0), 10.0, 3 * (6.2 - 0.2), -0.1 * 0.2),
        ((6.5, 0.0), 0.0, 3 * (6.5 - 0.5), -0.1 * 0.5),
        ((-1.0, 0.0), 0.0, 0.0, -0.1 * 7.0),
        ((6.0, 0.4), 0.0, 3 * (np.hypot(6.0, 0.4) - 0.4), -0.1 * 0.4),
    ],
)
def test_goal_terms(goal, success, progress, distance):
    t = terms_of(straight(), goal)
    assert t["success"] == pytest.approx(success)
    assert t["progress"] == pytest.approx(progress, rel=1e-6)
    assert t["distance"] == pytest.approx(distance, rel=1e-6, abs=1e-7)
    assert t["smoothness"] == pytest.approx(-0.1 * 0.25, rel=1e-6)
    assert t["zigzag"] == 0.0
    assert t["collision"] == 0.0 and t["inflated"] == 0.0


def test_goal_accepts_navdp_point_goal():
    a = terms_of(straight(), (6.0, 0.4))
    b = terms_of(straight(), (6.0, 0.4, 1.0))
    assert a == b


def test_staying_put_earns_nothing_with_the_goal_behind():
    """Scored against the true goal 3 m behind, a candidate that stays put has no success bonus
    (against the policy's clipped input goal, (0, 0.1), it would have one)."""
    stay = np.zeros((24, 2))
    pose, goal = jnp.array([0.0, 0.0, 0.0]), jnp.array([-3.0, 0.1])
    target = robot_frame(goal, pose)
    t = terms_of(stay, target)
    assert t["success"] == 0.0 and np.isclose(t["distance"], -0.1 * np.hypot(3.0, 0.1))
    assert terms_of(stay, goal_in_robot_frame(goal, pose))["success"] == 10.0


def test_smoothness_and_zigzag_alternating():
    h = np.arange(1, 25)
    traj = np.stack([0.1 * h, 0.1 * (-1.0) ** h], axis=-1)
    t = terms_of(traj, (2.4, 0.1))
    # every step is (0.1, +-0.2); 23 lateral steps alternate: 22 sign changes
    assert t["smoothness"] == pytest.approx(-0.1 * np.hypot(0.1, 0.2), rel=1e-6)
    assert t["zigzag"] == pytest.approx(-0.05 * 22 / 23, rel=1e-6)


@pytest.mark.parametrize("start, changes", [(13, 2), (2, 1), (24, 1)])
def test_zigzag_single_lateral_step(start, changes):
    # y jumps once, between p_{start-1} and p_start: steps 0..0, +, 0..0
    traj = straight()
    traj[start - 1 :, 1] = 0.1
    assert terms_of(traj, (6.0, 0.0))["zigzag"] == pytest.approx(-0.05 * changes / 23, rel=1e-6)


def test_collision_and_inflated():
    occ = EMPTY.at[20, 64].set(True)  # cell centred at (1.025, 0.025)
    infl = R.dilate(occ, CFG.inflation_radius / CFG.resolution)
    pts = (
        [(1.025, 0.025)] * 3  # in the obstacle cell
        + [(1.325, 0.025)] * 2  # 6 cells ahead: inflated only
        + [(1.375, 0.025)]  # 7 cells ahead: free
        + [(-0.5, 0.025), (7.0, 0.025)]  # outside the grid: free
        + [(5.025, 2.025)] * 16
    )
    t = terms_of(np.asarray(pts), (5.0, 2.0), occ, infl)
    assert t["collision"] == pytest.approx(-5.0 * 3 / 24)
    assert t["inflated"] == pytest.approx(-1.0 * 5 / 24)


def test_outside_grid_is_free():
    full = jnp.ones((NX, NY), bool)
    pts = jnp.asarray([[-0.01, 0.0], [6.41, 0.0], [1.0, 3.21], [1.0, -3.21], [1.0, 0.0]])
    np.testing.assert_array_equal(R.lookup(full, pts, CFG), [False, False, False, False, True])


def test_total_is_sum_of_terms():
    t = R.reward_terms(jnp.asarray(straight())[None], jnp.asarray([6.0, 0.0]), EMPTY, EMPTY, CFG)
    assert float(R.total(t)[0]) == pytest.approx(10 + 18 - 0.025, rel=1e-6)


def test_inflation_is_exact_disc():
    occ = np.zeros((NX, NY), bool)
    occ[64, 64] = occ[10, 0] = True
    infl = np.asarray(R.dilate(jnp.asarray(occ), 0.3 / 0.05))
    i, j = np.meshgrid(np.arange(NX), np.arange(NY), indexing="ij")
    expect = ((i - 64) ** 2 + (j - 64) ** 2 <= 36) | ((i - 10) ** 2 + j**2 <= 36)
    np.testing.assert_array_equal(infl, expect)
    assert infl[70, 64] and infl[64, 58] and infl[68, 68] and infl[69, 67]
    assert not infl[70, 65] and not infl[69, 68]
    assert expect[40:90, 40:90].sum() == 113


def image_rows():
    v = np.arange(224)[:, None] + 0.5
    u = np.arange(224)[None, :] + 0.5
    return v, u


def wall(distance, cols=slice(None)):
    d = np.zeros((224, 224, 1), np.float32)
    d[49:175, cols] = distance  # the camera's rows in NavDP's padded layout
    return d


def test_wall_lands_in_its_cells():
    dist = 2.025 - CFG.camera_x  # depth of a wall whose base-frame x is the centre of grid row 40
    occ, infl = R.occupancy_grids(jnp.asarray(wall(dist)), CFG)
    occ = np.asarray(occ)
    half_width = 111.5 * dist / CFG.fx  # outermost pixel centres
    j_lo = int(np.floor((-half_width + 3.2) / 0.05))
    j_hi = int(np.floor((half_width + 3.2) / 0.05))
    assert (j_lo, j_hi) == (40, 87)
    expect = np.zeros_like(occ)
    expect[40, j_lo : j_hi + 1] = True
    np.testing.assert_array_equal(occ, expect)
    assert np.asarray(infl)[34, 64] and not np.asarray(infl)[33, 64]


def test_camera_matches_the_robot():
    from mjx_envs import camera
    from mjx_envs.robot import DINGO
    assert (CFG.camera_x, CFG.camera_height) == (DINGO.cam_x, DINGO.cam_z)
    fx, fy, cx, cy = camera.intrinsics(camera.CameraConfig(), camera.NAVDP_SIZE, camera.NAVDP_HEIGHT)
    top = (camera.NAVDP_SIZE - camera.NAVDP_HEIGHT) / 2  # the rows of padding above the content
    np.testing.assert_allclose([CFG.fx, CFG.fy, CFG.cx, CFG.cy], [fx, fy, cx, cy + top], rtol=1e-6)


def test_rendered_wall_is_in_the_base_frame():
    """A wall whose near face is 2.02 m ahead of the robot's base, seen by the env's camera."""
    from mjx_envs import task
    from mjx_envs.scene.core import Parts

    parts = Parts()
    parts.box((2.12, 0.0, 0.3), (0.1, 1.0, 0.3))
    scene = parts.scene((-6, 6, -6, 6))
    _, depth = task.PointGoal(scene).render(scene, jnp.array([0.0, 0.0, 0.0]))
    occ, _ = R.occupancy_grids(depth, CFG)
    rows = np.flatnonzero(np.asarray(occ).any(axis=1))
    assert rows.min() == rows.max() == 40  # x in [2.00, 2.05)
    short = np.stack([np.linspace(0.075, 1.8, 24), np.zeros(24)], -1)
    through = np.stack([np.linspace(0.1, 2.4, 24), np.zeros(24)], -1)
    assert terms_of(short, (3.0, 0.0), occ)["collision"] == 0.0
    assert terms_of(through, (3.0, 0.0), occ)["collision"] < 0.0


def test_left_of_image_is_positive_y():
    occ, _ = R.occupancy_grids(jnp.asarray(wall(2.025, slice(0, 100))[..., 0]), CFG)
    cols = np.flatnonzero(np.asarray(occ).any(axis=0))
    assert cols.size and cols.min() >= 64


def test_floor_and_high_wall_are_not_obstacles():
    v, _ = image_rows()
    below = v - CFG.cy > 0
    floor = np.where(below, CFG.camera_height * CFG.fy / np.maximum(v - CFG.cy, 1e-3), 0.0)
    floor = np.broadcast_to(floor, (224, 224)).astype(np.float32).copy()
    floor[:49] = floor[175:] = 0.0
    occ, _ = R.occupancy_grids(jnp.asarray(floor), CFG)
    assert not np.asarray(occ).any()
    high = wall(2.025)
    height = CFG.camera_height - (v - CFG.cy) * 2.025 / CFG.fy
    high[np.broadcast_to(height <= 0.55, (224, 224))] = 0.0
    occ, _ = R.occupancy_grids(jnp.asarray(high), CFG)
    assert not np.asarray(occ).any()


def test_batch_matches_single_and_jits():
    rng = np.random.default_rng(0)
    traj = jnp.asarray(np.cumsum(rng.normal(0.1, 0.1, (2, 3, 24, 2)), axis=2), jnp.float32)
    goal = jnp.asarray([[2.0, 0.0], [1.0, -0.5]])
    depth = jnp.asarray(np.stack([wall(0.625), wall(1.025, slice(100, 224))]))
    fn = jax.jit(lambda t, g, d: R.batch_group_reward(t, g, d, CFG))
    out = fn(traj, goal, depth)
    assert out.shape == (2, 3)
    for b in range(2):
        single = R.group_reward(traj[b], goal[b], depth[b], CFG)
        np.testing.assert_allclose(out[b], single, rtol=1e-6)
