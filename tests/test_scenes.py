"""Scene families, padding, episodes and grid, USD and mesh import."""
import glob
import pathlib
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade

from mjx_envs import camera
from mjx_envs.scene import episodes as ep
from mjx_envs.scene.core import Parts, pad_scene, stack_scenes
from mjx_envs.scene.families import FAMILIES, generate, make_scene
from mjx_envs.scene.grid import Grid, GridConfig, footprint_clearance, geodesic, occupancy, path_lengths
from mjx_envs.scene.mesh import collision_boxes, load_mesh
from mjx_envs.scene.usd import load_usd

EPISODES = pathlib.Path(__file__).resolve().parent / "data" / "navdp_episodes"  # copies of ../shared/navdp/episodes


def _xf(prim, translate=(0, 0, 0), rotate=(0, 0, 0), scale=(1, 1, 1)):
    api = UsdGeom.XformCommonAPI(prim)
    api.SetTranslate(Gf.Vec3d(*translate))
    api.SetRotate(Gf.Vec3f(*rotate))
    api.SetScale(Gf.Vec3f(*scale))


def _stage(path, up="Y", mpu=0.01):
    s = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(s, up)
    UsdGeom.SetStageMetersPerUnit(s, mpu)
    return s


def author_usd(folder, mpu=0.01) -> str:
    """A Y-up stage in centimetres (``mpu`` scales all lengths): a table asset referenced once, instanced
    twice and once tilted, a payload crate, an invisible and a guide cube."""
    k = 0.01 / mpu  # file units per centimetre
    folder = pathlib.Path(folder)
    a = _stage(folder / "table.usda", mpu=mpu)
    a.SetDefaultPrim(UsdGeom.Xform.Define(a, "/Table").GetPrim())
    top = UsdGeom.Cube.Define(a, "/Table/top")
    top.GetSizeAttr().Set(1.0)
    top.CreateDisplayColorAttr([(0.7, 0.5, 0.3)])
    _xf(top, (0, 73 * k, 0), scale=(120 * k, 4 * k, 80 * k))
    for i, (x, z) in enumerate(((55, 35), (-55, 35), (55, -35), (-55, -35))):
        leg = UsdGeom.Cylinder.Define(a, f"/Table/leg{i}")
        leg.GetAxisAttr().Set("Y")
        leg.GetRadiusAttr().Set(3.0 * k)
        leg.GetHeightAttr().Set(71.0 * k)
        _xf(leg, (x * k, 35.5 * k, z * k))
    deco = UsdGeom.Mesh.Define(a, "/Table/deco")
    deco.GetPointsAttr().Set([(x * k, y * k, z * k) for x, y, z in
                              ((-20, 75, -20), (20, 75, -20), (20, 75, 20), (-20, 75, 20), (0, 110, 0))])
    deco.GetFaceVertexCountsAttr().Set([4, 3, 3, 3, 3])
    deco.GetFaceVertexIndicesAttr().Set([0, 3, 2, 1, 0, 1, 4, 1, 2, 4, 2, 3, 4, 3, 0, 4])
    ball = UsdGeom.Sphere.Define(a, "/Table/ball")
    ball.GetRadiusAttr().Set(10.0 * k)
    _xf(ball, (40 * k, 20 * k, 0))
    cap = UsdGeom.Capsule.Define(a, "/Table/bar")
    cap.GetAxisAttr().Set("X")
    cap.GetRadiusAttr().Set(4.0 * k)
    cap.GetHeightAttr().Set(60.0 * k)
    _xf(cap, (0, 40 * k, 0))
    a.Save()
    c = _stage(folder / "crate.usda", mpu=mpu)
    c.SetDefaultPrim(UsdGeom.Xform.Define(c, "/Crate").GetPrim())
    UsdGeom.Cube.Define(c, "/Crate/box").GetSizeAttr().Set(50.0 * k)
    c.Save()
    s = _stage(folder / "scene.usda", mpu=mpu)
    UsdGeom.Xform.Define(s, "/World")
    for name, t, r, inst in (("A", (200, 0, 100), (0, 0, 0), False), ("B", (-200, 0, -100), (0, 30, 0), True),
                             ("C", (0, 0, 300), (0, 0, 0), True), ("Tilted", (-300, 0, 300), (15, 0, 0), False)):
        x = UsdGeom.Xform.Define(s, f"/World/{name}")
        x.GetPrim().GetReferences().AddReference("./table.usda")
        x.GetPrim().SetInstanceable(inst)
        _xf(x, tuple(v * k for v in t), r)
    p = UsdGeom.Xform.Define(s, "/World/P")
    p.GetPrim().GetPayloads().AddPayload("./crate.usda")
    _xf(p, (300 * k, 25 * k, -300 * k))
    hidden = UsdGeom.Cube.Define(s, "/World/hidden")
    hidden.MakeInvisible()
    _xf(hidden, (0, 50 * k, -500 * k), scale=(50 * k,) * 3)
    guide = UsdGeom.Cube.Define(s, "/World/guide")
    guide.GetPurposeAttr().Set(UsdGeom.Tokens.guide)
    _xf(guide, (500 * k, 50 * k, 0), scale=(50 * k,) * 3)
    s.Save()
    return str(folder / "scene.usda")


# --- families, padding, spec ------------------------------------------------------------------

@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_families_are_deterministic_and_padded(family):
    (a, ea), (b, eb), (c, _) = generate(family, 3, 6), generate(family, 3, 6), generate(family, 4, 6)
    for name in a.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(ea.start, eb.start)
    assert not np.array_equal(a.box_pos, c.box_pos)
    assert a.sizes == c.sizes == FAMILIES[family].sizes
    stacked = stack_scenes([a, c])
    assert stacked.box_pos.shape == (2, a.sizes[0], 3) and stacked.tri.shape[:2] == (2, a.sizes[2])
    lo, hi = FAMILIES[family].distance
    d = np.linalg.norm(ea.start[:, :2] - ea.goal, axis=-1)
    assert np.all((d >= lo - 0.01) & (d <= hi + 0.01)) and np.all(ea.geodesic >= d - 1e-3)


def test_home_has_rooms_doors_and_furniture():
    scene, _ = generate("home", 0, 1)
    valid = scene.box_valid
    top = scene.box_pos[valid, 2] + scene.box_half[valid, 2]
    assert np.sum(np.isclose(top, FAMILIES["home"].wall_height)) >= 8  # walls
    lintel = np.isclose(scene.box_pos[valid, 2] - scene.box_half[valid, 2], FAMILIES["home"].door_height)
    assert lintel.sum() >= 4  # doors
    legs = np.isclose(scene.cyl_radius[scene.cyl_valid], 0.025).sum() + np.isclose(scene.box_half[valid, 0], 0.02).sum()
    assert legs >= 8
    seats = np.isclose(scene.box_pos[valid, 2], 0.45) & np.isclose(scene.box_half[valid, 2], 0.02)
    assert seats.any()  # chair seats above the 0.3 m camera


def test_make_scene_specs_and_errors(tmp_path):
    a, ea = make_scene("cluttered-easy:2", n_episodes=3)
    b, eb = generate("cluttered-easy", 2, 3)
    np.testing.assert_array_equal(a.box_pos, b.box_pos)
    np.testing.assert_array_equal(ea.goal, eb.goal)
    padded, _ = make_scene("cluttered-easy:2", n_episodes=1, sizes=(64, 48, 8))
    assert padded.sizes == (64, 48, 8) and padded.box_valid.sum() == a.box_valid.sum()
    for bad, msg in (("nowhere", "FAMILY:SEED"), ("forest:1", "unknown scene family"), ("home:x", "not an integer"),
                     (f"usd:{tmp_path}/none.usda", "does not exist"), (f"mesh:{tmp_path}/none.obj", "does not exist"),
                     ("mesh:x.obj?scale", "key=value"), ("usd:x.usda?scale=2", "unknown usd scene option"),
                     ("home:1?distance=5", "MIN-MAX"), ("home:1?distance=6-2", "MIN-MAX"),
                     ("home:1?seed=3", "unknown family scene option"), ("mesh:x.obj?distance=a-b", "MIN-MAX")):
        with pytest.raises(ValueError, match=msg):
            make_scene(bad, n_episodes=1)
    with pytest.raises(ValueError, match="padded sizes"):
        _overfull()
    with pytest.raises(ValueError, match="different padded sizes"):
        stack_scenes([a, padded])


def test_distance_option_changes_only_the_episodes():
    base, _ = make_scene("cluttered-hard:3", n_episodes=6)
    short, eps = make_scene("cluttered-hard:3?distance=2-5", n_episodes=6)
    np.testing.assert_array_equal(base.box_pos, short.box_pos)
    euclid = np.linalg.norm(eps.goal - eps.start[:, :2], axis=-1)
    assert np.all((euclid >= 2.0) & (euclid <= 5.0)) and np.all(eps.geodesic >= euclid - 1e-3)


def _overfull():
    p = Parts()
    p.box((0, 0, 0.5), (0.5, 0.5, 0.5))
    return p.scene((-1, 1, -1, 1), (0, 1, 0))


# --- episodes and grid ------------------------------------------------------------------------

def test_episode_files_round_trip(tmp_path):
    scene, eps = generate("cluttered-hard", 1, 8)
    path = ep.write_pairs(tmp_path / f"hard_1{ep.SUFFIX}", eps)
    pairs = ep.read_pairs(path)
    assert pairs.dtype == np.float64 and pairs.shape == (8, 5)
    back = ep.from_pairs(pairs, occupancy(scene))
    np.testing.assert_allclose(back.start, eps.start, atol=1e-6)
    np.testing.assert_allclose(back.goal, eps.goal, atol=1e-6)
    np.testing.assert_allclose(back.geodesic, eps.geodesic, rtol=1e-5)
    np.save(tmp_path / "bad.npy", np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        ep.read_pairs(tmp_path / "bad.npy")
    with pytest.raises(ValueError, match="cannot read"):
        ep.read_pairs(tmp_path / "missing.npy")
    np.save(tmp_path / "ints.npy", np.round(pairs).astype(np.int64))
    with pytest.raises(ValueError, match="floating point.*int64"):
        ep.read_pairs(tmp_path / "ints.npy")
    np.savez(tmp_path / "pairs.npz", pairs=pairs)
    with pytest.raises(ValueError, match="one .npy array.*NpzFile"):
        ep.read_pairs(tmp_path / "pairs.npz")
    far = pairs.copy()
    far[2, 2:4] = 500.0  # a goal far outside the scene
    with pytest.raises(ValueError, match="pairs 2: goal not reachable"):
        ep.from_pairs(far, occupancy(scene))
    spec = f"cluttered-hard:1?episodes={path}"
    np.testing.assert_allclose(make_scene(spec, n_episodes=1)[1].goal, eps.goal, atol=1e-6)
    with pytest.raises(ValueError, match="exclude each other"):
        make_scene(spec + "&distance=2-5", n_episodes=1)


def test_reads_navdp_sample_files():
    files = sorted(glob.glob(str(EPISODES / f"*{ep.SUFFIX}")))
    assert len(files) == 3
    for f in files:
        pairs = ep.read_pairs(f)
        eps = ep.from_pairs(pairs)
        assert pairs.shape == (100, 5) and np.all(np.isnan(eps.geodesic))
        d = np.linalg.norm(eps.start[:, :2] - eps.goal, axis=-1)
        if "cluttered" in f:
            assert d.min() >= 10.0 and d.max() <= 30.0
        assert np.all(np.abs(eps.start[:, 2]) <= np.pi)


def test_sampled_pairs_are_reachable_and_geodesic():
    scene, eps = generate("home", 2, 10)
    grid = occupancy(scene)
    assert grid.is_free(eps.start[:, :2]).all() and grid.is_free(eps.goal).all()
    dist = geodesic(grid, eps.start[:, :2])
    ij = grid.cell(eps.goal)
    on_grid = dist[np.arange(10), ij[:, 0], ij[:, 1]]  # the 8-connected path the pulled one shortens
    euclid = np.linalg.norm(eps.goal - eps.start[:, :2], axis=-1)
    assert np.all(np.isfinite(eps.geodesic))
    assert np.all(eps.geodesic >= euclid - 1e-4) and np.all(eps.geodesic <= on_grid + 1e-4)


def test_grid_marks_the_robots_height_band():
    p = Parts()
    p.box((0, 0, 0.5), (1.0, 0.1, 0.5), np.pi / 4)  # wall segment at 45 degrees
    p.box((3, 0, 0.72), (0.5, 0.5, 0.02))  # table top above the band
    p.box((3, 3, 0.45), (0.2, 0.2, 0.02))  # chair seat inside it
    p.cylinder((-3, 0, 0.3), 0.05, 0.3)  # thin leg
    grid = occupancy(p.scene((-5, 5, -5, 5)), GridConfig(radius=0.0))
    occ = lambda x, y: grid.occupied[tuple(grid.cell([x, y]))]
    assert occ(0.5, 0.5) and occ(-0.6, -0.6) and not occ(0.5, -0.5)
    assert not occ(3, 0) and occ(3, 3) and occ(-3, 0) and occ(-3.04, 0.0)
    assert occ(5.2, 0) and not occ(4.8, 4.8)  # outside the bounds is blocked


def test_geodesic_goes_around_a_wall():
    p = Parts()
    p.box((0, 0, 1), (0.1, 3.0, 1))  # wall x = 0, y in [-3, 3]
    grid = occupancy(p.scene((-5, 5, -5, 5)), GridConfig(radius=0.2))
    d = geodesic(grid, [[-2.0, 0.0]])[0]
    ij = grid.cell([2.0, 0.0])
    around = 2 * np.hypot(2.0, 3.4)  # past the wall's end, inflated
    assert around - 0.2 < d[ij[0], ij[1]] < around * 1.1  # 8-connected paths are up to 8 % longer


def test_path_length_is_any_angle():
    grid = occupancy(Parts().scene((-10, 10, -10, 10)), GridConfig(radius=0.2))
    start, goals = np.array([-5.0, -1.0]), np.array([[5.0, 3.142], [4.3, -1.0], [-5.0, -1.0]])
    lengths = path_lengths(grid, start, goals)  # empty arena: straight lines, whatever the angle
    np.testing.assert_allclose(lengths, np.linalg.norm(goals - start, axis=-1), atol=1e-9)
    d = geodesic(grid, [start])[0][tuple(grid.cell(goals[0]))]
    assert d > 1.05 * lengths[0]  # the 8-connected grid path at ~22 degrees


def test_path_length_goes_around_a_wall():
    p = Parts()
    p.box((0, 0, 1), (0.1, 3.0, 1))  # wall x = 0, y in [-3, 3]
    grid = occupancy(p.scene((-5, 5, -5, 5)), GridConfig(radius=0.2))
    (length,) = path_lengths(grid, [-2.0, 0.0], [[2.0, 0.0]])
    around = 2 * np.hypot(2.0, 3.4)  # past the wall's end, inflated
    assert around - 0.05 < length < around + 0.2
    assert np.isinf(path_lengths(occupancy(Parts().scene((-5, 5, -5, 5))), [0.0, 0.0], [[9.0, 0.0]])[0])


def test_no_reachable_pair_is_a_clear_error():
    p = Parts()
    p.box((0, 0, 1), (10, 10, 1))
    with pytest.raises(ep.NoReachableEpisode, match="no reachable start/goal"):
        ep.sample(occupancy(p.scene((-2, 2, -2, 2))), np.random.default_rng(0), 4, 1.0, 2.0)
    open_, _ = generate("cluttered-easy", 0, 1)
    with pytest.raises(ep.NoReachableEpisode, match="no reachable start/goal"):
        ep.sample(occupancy(open_), np.random.default_rng(0), 4, 60.0, 70.0, max_tries=3)


def test_footprint_clearance_hand_values():
    p = Parts()
    p.box((0, 0, 0.25), (1.0, 0.5, 0.25))  # footprint x in [-1, 1], y in [-0.5, 0.5]
    p.cylinder((4, 0, 0.25), 0.5, 0.25)
    p.box((0, 3, 2.0), (1.0, 1.0, 0.2))  # above the band: ignored
    pts = [[2.0, 0.0], [0.0, 1.5], [2.0, 1.5], [3.0, 0.0], [0.0, 0.0], [9.5, 0.0]]
    d = footprint_clearance(p.scene((-10, 10, -10, 10)), pts)
    np.testing.assert_allclose(d, [1.0, 1.0, np.hypot(1.0, 1.0), 0.5, 0.0, 0.5], atol=1e-9)


def test_generated_starts_leave_the_base_clear_of_obstacles():
    """The base's capsule (not only its centre's free cell) clears every obstacle at its start heading."""
    for spec in ("home:1", "cluttered-hard:0"):
        family, seed = spec.split(":")
        scene, e = generate(family, int(seed), 48)
        clear = [ep._base_clearance(lambda q: footprint_clearance(scene, q), s[:2], s[2], ep.BASE)[0] for s in e.start]
        assert min(clear) >= ep.BASE[1]


def test_base_capsule_matches_the_robot():
    from mjx_envs.robot import RobotSpec
    r = RobotSpec()
    assert ep.BASE == pytest.approx((r.length / 2 - r.width / 2, r.width / 2))


def test_starts_with_fewer_goals_in_range_than_asked_still_give_pairs():
    occupied = np.ones((7, 3), bool)
    occupied[1:6, 1] = False  # a corridor of 5 free cells: only its two ends are 0.4 m apart
    grid = Grid(occupied=occupied, inflated=occupied.copy(), origin=np.zeros(2), resolution=0.1)
    e = ep.sample(grid, np.random.default_rng(0), 4, 0.35, 0.45, goals_per_start=4)
    assert np.allclose(np.abs(e.start[:, 0] - e.goal[:, 0]), 0.4, atol=1e-6)
    np.testing.assert_allclose(e.geodesic, 0.4, atol=1e-6)


# --- USD ---------------------------------------------------------------------------------------

def test_usd_transforms_units_up_axis_references_instances(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scene = load_usd(author_usd(tmp_path))
    vis = scene.box_valid & scene.box_visible
    key = lambda p: tuple(round(float(x), 3) for x in p)
    tops = {key(p): (h, y) for p, h, y in zip(scene.box_pos[vis], scene.box_half[vis], scene.box_yaw[vis])}
    # stage (x, y, z) cm, Y-up -> world (x, -z, y) m; the table top is 73 cm up
    for centre, yaw in (((2.0, -1.0, 0.73), 0.0), ((-2.0, 1.0, 0.73), np.radians(30)), ((0.0, -3.0, 0.73), 0.0)):
        half, got = tops.pop(centre)
        np.testing.assert_allclose(half, (0.6, 0.4, 0.02), atol=1e-6)
        assert abs(np.sin(got - yaw)) < 1e-6
    (crate, (half, _)), = tops.items()  # the payload; the invisible and guide cubes are gone
    np.testing.assert_allclose(crate, (3.0, 3.0, 0.25), atol=1e-6)
    np.testing.assert_allclose(half, 0.25, atol=1e-6)
    cyl = scene.cyl_valid
    assert cyl.sum() == 12  # 4 legs x (reference + 2 instances); the tilted table's are triangles
    np.testing.assert_allclose(scene.cyl_radius[cyl], 0.03, atol=1e-6)
    np.testing.assert_allclose(scene.cyl_half_height[cyl], 0.355, atol=1e-6)
    np.testing.assert_allclose(scene.cyl_pos[cyl, 2], 0.355, atol=1e-6)
    tri = scene.tri[scene.tri_valid]
    assert tri[..., 2].max() < 1.2
    assert np.any(np.all(np.abs(tri.reshape(-1, 3) - (2.0, -1.0, 1.10)) < 1e-5, -1))  # deco apex of A


def test_usd_units_are_honoured(tmp_path):
    (tmp_path / "cm").mkdir()
    (tmp_path / "m").mkdir()
    a, b = load_usd(author_usd(tmp_path / "cm", 0.01)), load_usd(author_usd(tmp_path / "m", 1.0))
    for name in ("box_pos", "box_half", "cyl_pos", "cyl_radius", "tri"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-5)
    c, _ = make_scene(f"usd:{tmp_path}/cm/scene.usda?meters_per_unit=0.02&seed=1", n_episodes=2)
    np.testing.assert_allclose(c.cyl_radius[c.cyl_valid], 0.06, atol=1e-6)  # the override wins


def test_usd_errors_and_warnings(tmp_path):
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\nthis is not usd {")
    with pytest.raises(ValueError, match="cannot open USD stage"):
        load_usd(bad)
    with pytest.raises(ValueError, match="does not exist"):
        load_usd(tmp_path / "missing.usd")
    s = _stage(tmp_path / "nan.usda", up="Z", mpu=1.0)
    m = UsdGeom.Mesh.Define(s, "/bad")
    m.GetPointsAttr().Set([(0, 0, 0), (1, 0, float("nan")), (0, 1, 0)])
    m.GetFaceVertexCountsAttr().Set([3])
    m.GetFaceVertexIndicesAttr().Set([0, 1, 2])
    s.Save()
    with pytest.raises(ValueError, match="/bad: non-finite points"):
        load_usd(tmp_path / "nan.usda")
    m.GetPointsAttr().Set([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    m.GetFaceVertexIndicesAttr().Set([0, 1, 7])
    s.Save()
    with pytest.raises(ValueError, match="malformed"):
        load_usd(tmp_path / "nan.usda")
    s = _stage(tmp_path / "cone.usda", up="Z", mpu=1.0)
    UsdGeom.Cone.Define(s, "/cone")
    s.Save()
    with pytest.warns(UserWarning, match="Cone is not supported"):
        with pytest.raises(ValueError, match="no supported visible geometry"):
            load_usd(tmp_path / "cone.usda")


def _down(scene, x, y):
    """Depth of a ray cast straight down from 2 m at (x, y)."""
    return float(camera.cast(scene, jnp.array([[x, y, 2.0]]), jnp.array([[0.0, 0.0, -1.0]]))[0][0])


def test_usd_mesh_holes_and_concave_faces(tmp_path):
    s = _stage(tmp_path / "faces.usda", up="Z", mpu=1.0)
    m = UsdGeom.Mesh.Define(s, "/quads")  # two unit squares at 0.3 m, the second a hole
    m.GetPointsAttr().Set([(0, 0, .3), (1, 0, .3), (1, 1, .3), (0, 1, .3), (2, 0, .3), (3, 0, .3), (3, 1, .3), (2, 1, .3)])
    m.GetFaceVertexCountsAttr().Set([4, 4])
    m.GetFaceVertexIndicesAttr().Set(list(range(8)))
    m.GetHoleIndicesAttr().Set([1])
    u = UsdGeom.Mesh.Define(s, "/u")  # a U-shaped octagon (area 5) with a notch over x in (1, 2), y > 1
    u.GetPointsAttr().Set([(0, 2, .3), (3, 2, .3), (3, 4, .3), (2, 4, .3), (2, 3, .3), (1, 3, .3), (1, 4, .3), (0, 4, .3)])
    u.GetFaceVertexCountsAttr().Set([8])
    u.GetFaceVertexIndicesAttr().Set(list(range(8)))
    s.Save()
    scene = load_usd(tmp_path / "faces.usda")
    tri = scene.tri[scene.tri_valid].astype(np.float64)
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1).sum() / 2
    assert len(tri) == 2 + 6 and abs(area - (1 + 5)) < 1e-5
    assert abs(_down(scene, 0.5, 0.5) - 1.7) < 1e-4  # the face
    assert abs(_down(scene, 2.5, 0.5) - 2.0) < 1e-4  # the hole: the floor
    assert abs(_down(scene, 1.5, 3.5) - 2.0) < 1e-4  # the notch: the floor
    assert abs(_down(scene, 2.5, 3.5) - 1.7) < 1e-4  # an arm of the U


def test_usd_point_instancer_draws_each_instance(tmp_path):
    s = _stage(tmp_path / "pi.usda", up="Z", mpu=1.0)
    pi = UsdGeom.PointInstancer.Define(s, "/PI")
    UsdGeom.XformCommonAPI(pi.GetPrim()).SetTranslate(Gf.Vec3d(0, 0, 0.1))
    cube = UsdGeom.Cube.Define(s, "/PI/protos/cube")
    cube.GetSizeAttr().Set(1.0)
    UsdGeom.XformCommonAPI(cube.GetPrim()).SetScale(Gf.Vec3f(1, 2, 1))  # the prototype root's own transform
    pi.CreatePrototypesRel().SetTargets([cube.GetPath()])
    pi.CreateProtoIndicesAttr().Set([0, 0, 0])
    pi.CreatePositionsAttr().Set([(3, 0, .5), (0, 3, .5), (-3, 0, .5)])
    pi.CreateOrientationsAttr().Set([Gf.Quath(1, 0, 0, 0), Gf.Quath(np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)),
                                     Gf.Quath(1, 0, 0, 0)])
    pi.InvisId(2, Usd.TimeCode.Default())
    s.Save()
    scene = load_usd(tmp_path / "pi.usda")
    vis = scene.box_valid & scene.box_visible
    order = np.argsort(scene.box_pos[vis, 0])[::-1]
    np.testing.assert_allclose(scene.box_pos[vis][order], [(3, 0, .6), (0, 3, .6)], atol=1e-5)
    # orientations are half-precision quaternions by the schema: a unit-scale error of 2e-4
    np.testing.assert_allclose(scene.box_half[vis][order], [(.5, 1, .5), (.5, 1, .5)], atol=1e-3)
    np.testing.assert_allclose(np.sin(scene.box_yaw[vis][order] - [0, np.pi / 2]), 0, atol=1e-3)
    pi.CreateProtoIndicesAttr().Set([0, 0, 1])
    s.Save()
    with pytest.raises(ValueError, match="/PI: malformed"):
        load_usd(tmp_path / "pi.usda")


def test_usd_unresolved_reference_and_faceless_mesh(tmp_path):
    s = _stage(tmp_path / "ref.usda", up="Z", mpu=1.0)
    UsdGeom.Xform.Define(s, "/R").GetPrim().GetReferences().AddReference("./gone.usda")
    UsdGeom.Cube.Define(s, "/C")
    s.Save()
    with pytest.raises(ValueError, match="ref.usda: cannot resolve .*gone.usda"):
        load_usd(tmp_path / "ref.usda")
    s = _stage(tmp_path / "faceless.usda", up="Z", mpu=1.0)
    m = UsdGeom.Mesh.Define(s, "/M")
    m.GetPointsAttr().Set([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    m.GetFaceVertexCountsAttr().Set([])
    m.GetFaceVertexIndicesAttr().Set([])
    UsdGeom.Cube.Define(s, "/C")
    s.Save()
    with pytest.warns(UserWarning, match="/M has no points or faces"):
        assert load_usd(tmp_path / "faceless.usda").box_visible.sum() == 1


def test_usd_display_color_is_inherited(tmp_path):
    s = _stage(tmp_path / "colour.usda", up="Z", mpu=1.0)
    parent = UsdGeom.Xform.Define(s, "/red")
    UsdGeom.PrimvarsAPI(parent.GetPrim()).CreatePrimvar(
        "displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.constant).Set([Gf.Vec3f(1, 0, 0)])
    UsdGeom.Cube.Define(s, "/red/inherits")
    UsdGeom.Cube.Define(s, "/red/own").GetDisplayColorAttr().Set([Gf.Vec3f(0, 0, 1)])
    UsdGeom.XformCommonAPI(s.GetPrimAtPath("/red/own")).SetTranslate(Gf.Vec3d(3, 0, 0))
    s.Save()
    scene = load_usd(tmp_path / "colour.usda")
    vis = scene.box_valid & scene.box_visible
    rgb = scene.box_rgb[vis][np.argsort(scene.box_pos[vis, 0])]
    np.testing.assert_allclose(rgb, [(1, 0, 0), (0, 0, 1)])


def test_usd_preview_surface_colour_wins_over_display_color(tmp_path):
    s = _stage(tmp_path / "material.usda", up="Z", mpu=1.0)

    def material(name, colour=None, texture=False):
        mat = UsdShade.Material.Define(s, f"/Looks/{name}")
        shader = UsdShade.Shader.Define(s, f"/Looks/{name}/surface")
        shader.CreateIdAttr("UsdPreviewSurface")
        if colour is not None:
            shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*colour))
        if texture:
            tex = UsdShade.Shader.Define(s, f"/Looks/{name}/tex")
            tex.CreateIdAttr("UsdUVTexture")
            shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
                tex.ConnectableAPI(), "rgb")
        mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        return mat

    group = UsdGeom.Xform.Define(s, "/green")
    UsdShade.MaterialBindingAPI.Apply(group.GetPrim()).Bind(material("green", (0, 1, 0)))
    cubes = {}
    for i, name in enumerate(["/green/inherits", "/green/over_display", "/textured", "/unauthored"]):
        cubes[name] = UsdGeom.Cube.Define(s, name)
        cubes[name].GetDisplayColorAttr().Set([Gf.Vec3f(0, 0, 1)])
        UsdGeom.XformCommonAPI(cubes[name].GetPrim()).SetTranslate(Gf.Vec3d(3 * i, 0, 0))
    UsdShade.MaterialBindingAPI.Apply(cubes["/textured"].GetPrim()).Bind(material("tex", texture=True))
    UsdShade.MaterialBindingAPI.Apply(cubes["/unauthored"].GetPrim()).Bind(material("plain"))
    s.Save()
    scene = load_usd(tmp_path / "material.usda")
    vis = scene.box_valid & scene.box_visible
    rgb = scene.box_rgb[vis][np.argsort(scene.box_pos[vis, 0])]
    # bound material (inherited binding too), a textured one falls back to displayColor, an
    # unauthored diffuseColor is UsdPreviewSurface's 0.18 grey
    np.testing.assert_allclose(rgb, [(0, 1, 0), (0, 1, 0), (0, 0, 1), (0.18, 0.18, 0.18)], atol=1e-6)


def test_an_empty_mesh_file_is_named(tmp_path):
    (tmp_path / "empty.obj").write_text("")
    with pytest.raises(ValueError, match="empty.obj: .*no triangles read"):
        load_mesh(tmp_path / "empty.obj")


def test_collision_boxes_cover_visible_geometry_below_robot_height(tmp_path):
    scene = load_usd(author_usd(tmp_path))
    band = GridConfig().band
    tri = scene.tri[scene.tri_valid].astype(np.float64)
    rng = np.random.default_rng(0)
    w = rng.dirichlet(np.ones(3), (len(tri), 40))
    pts = np.einsum("tkv,tvd->tkd", w, tri).reshape(-1, 3)
    pts = np.concatenate([pts, tri.reshape(-1, 3)])
    pts = pts[(pts[:, 2] > band[0]) & (pts[:, 2] < band[1])]
    assert len(pts) > 1000
    boxes = ~scene.box_visible & scene.box_valid
    lo = scene.box_pos[boxes] - scene.box_half[boxes] - 1e-5
    hi = scene.box_pos[boxes] + scene.box_half[boxes] + 1e-5
    inside = np.all((pts[:, None] >= lo) & (pts[:, None] <= hi), -1).any(1)
    assert inside.all(), pts[~inside][:5]
    assert np.all(np.isclose(lo[:, 2], -1e-5)) and np.all(np.isclose(hi[:, 2], band[1] + 1e-5))
    centre, half = collision_boxes(np.zeros((0, 3, 3)))
    assert centre.shape == (0, 3)


# --- meshes ------------------------------------------------------------------------------------

@pytest.mark.parametrize("ext", ["obj", "stl", "ply", "glb"])
def test_mesh_formats_scale_and_up(tmp_path, ext):
    box = trimesh.creation.box((100, 50, 200))  # cm, Y-up: 0.5 m tall, 2 m deep
    box.apply_translation((300, 100, 0))
    path = tmp_path / f"box.{ext}"
    box.export(path)
    scene = load_mesh(path, scale=0.01, up="y")
    tri = scene.tri[scene.tri_valid]
    assert len(tri) == 12
    np.testing.assert_allclose(tri.reshape(-1, 3).min(0), (2.5, -1.0, 0.75), atol=1e-5)
    np.testing.assert_allclose(tri.reshape(-1, 3).max(0), (3.5, 1.0, 1.25), atol=1e-5)
    z_up = load_mesh(path)
    assert np.ptp(z_up.tri[z_up.tri_valid][..., 2]) == pytest.approx(200.0, abs=1e-3)
    (tmp_path / "junk.obj").write_bytes(b"\x00\x01garbage")
    with pytest.raises(ValueError, match=r"junk\.obj.*(cannot read mesh|no triangles read)"):
        load_mesh(tmp_path / "junk.obj")
    with pytest.raises(ValueError, match="up axis"):
        load_mesh(path, up="x")
    assert pad_scene(scene, (64, 0, 16)).sizes == (64, 0, 16)
