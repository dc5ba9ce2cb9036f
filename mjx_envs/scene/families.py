"""Procedural scene families and the scene spec parser.

``cluttered-easy`` / ``cluttered-hard``: boxes (random yaw) and upright cylinders scattered
in a walled 30 m x 30 m arena, sparse or dense. ``home``: a house of rooms on both sides of a
corridor, joined to it (and sometimes to each other) by doors with lintels, furnished with
parts: tables and chairs on legs (tops above the 0.3 m camera), desks, beds, sofas,
cabinets and shelves. Every scene of a family is padded to the family's sizes so that
scenes stack; everything is deterministic in the seed.

``make_scene(spec)`` takes ``FAMILY:SEED``, ``usd:PATH`` or ``mesh:PATH``; options follow
a ``?`` as ``key=value`` pairs joined by ``&``: ``episodes=FILE`` (NavDP pairs to use
instead of sampling; any spec), ``seed=N`` (episode sampling of imported scenes), ``distance=MIN-MAX``
(start-goal distance range of sampled episodes, m; any spec, e.g. ``cluttered-hard:3?distance=3-6``:
the same scene with other episodes), ``up=y|z`` (the file's up axis), for meshes ``scale=F``
(metres per file unit, default 1) and for USD ``meters_per_unit=F`` (overrides the stage's).
"""
from __future__ import annotations

import dataclasses
import zlib
from functools import partial

import numpy as np

from mjx_envs.scene import episodes as ep
from mjx_envs.scene.core import Parts, Scene, pad_scene
from mjx_envs.scene.grid import GridConfig, footprint_clearance, occupancy


@dataclasses.dataclass(frozen=True)
class ClutterConfig:
    half_extent: float = 15.0  # navigable arena [-h, h]^2
    boxes: tuple[int, int] = (10, 16)  # count range
    cylinders: tuple[int, int] = (8, 14)
    box_side: tuple[float, float] = (0.3, 1.6)  # m, full footprint sides
    height: tuple[float, float] = (0.4, 2.0)  # m
    cyl_radius: tuple[float, float] = (0.12, 0.6)
    wall_height: float = 1.5
    wall_thickness: float = 0.2
    distance: tuple[float, float] = (10.0, 30.0)  # start-goal, m
    sizes: tuple[int, int, int] = (48, 40, 0)


@dataclasses.dataclass(frozen=True)
class HomeConfig:
    length: tuple[float, float] = (10.0, 16.0)  # house along x, m
    width: tuple[float, float] = (8.0, 11.0)  # along y
    corridor: tuple[float, float] = (1.4, 1.8)
    room: tuple[float, float] = (3.0, 5.0)  # room widths along the corridor
    door: tuple[float, float] = (0.9, 1.1)
    side_door: float = 0.4  # chance of a door between neighbouring rooms
    wall_height: float = 2.5
    wall_thickness: float = 0.1
    door_height: float = 2.0
    distance: tuple[float, float] = (3.0, 12.0)
    sizes: tuple[int, int, int] = (192, 64, 0)


FAMILIES = {
    "cluttered-easy": ClutterConfig(),
    "cluttered-hard": ClutterConfig(boxes=(36, 44), cylinders=(28, 36)),
    "home": HomeConfig(),
}


def _rng(family: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(family.encode()), int(seed)])


# --- cluttered arenas -----------------------------------------------------------------------

def cluttered(rng: np.random.Generator, cfg: ClutterConfig) -> Scene:
    """Walls around [-h, h]^2, then boxes and cylinders at uniform positions."""
    p, h, t = Parts(), cfg.half_extent, cfg.wall_thickness
    z = cfg.wall_height / 2
    wall = (0.75, 0.75, 0.72)
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        half = (t / 2, h + t, z) if sx else (h + t, t / 2, z)
        p.box((sx * (h + t / 2), sy * (h + t / 2), z), half, 0.0, wall)
    for _ in range(rng.integers(cfg.boxes[0], cfg.boxes[1] + 1)):
        hz = rng.uniform(*cfg.height) / 2
        p.box((*rng.uniform(-h, h, 2), hz), (*(rng.uniform(*cfg.box_side, 2) / 2), hz), rng.uniform(-np.pi, np.pi),
              rng.uniform(0.15, 0.9, 3))
    for _ in range(rng.integers(cfg.cylinders[0], cfg.cylinders[1] + 1)):
        hz = rng.uniform(*cfg.height) / 2
        p.cylinder((*rng.uniform(-h, h, 2), hz), rng.uniform(*cfg.cyl_radius), hz, rng.uniform(0.15, 0.9, 3))
    return p.scene((-h, h, -h, h), cfg.sizes, floor_rgb=[[0.5, 0.5, 0.47], [0.4, 0.4, 0.38]])


# --- homes ----------------------------------------------------------------------------------

def _rot(yaw, xy):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]])


class _Furnisher:
    """Adds furniture parts in a local frame (centre, yaw) to ``parts``."""

    def __init__(self, parts: Parts, rng: np.random.Generator):
        self.p, self.rng = parts, rng

    def block(self, c, yaw, local, half, rgb):
        """A box part centred at ``local`` (x, y, z) in the item frame."""
        self.p.box((*(np.asarray(c) + _rot(yaw, local[:2])), local[2]), half, yaw, rgb)

    def legs(self, c, yaw, w, d, h, rgb, inset=0.05):
        round_legs = self.rng.random() < 0.5
        for sx in (-1, 1):
            for sy in (-1, 1):
                xy = np.asarray(c) + _rot(yaw, (sx * (w / 2 - inset), sy * (d / 2 - inset)))
                if round_legs:
                    self.p.cylinder((*xy, h / 2), 0.025, h / 2, rgb)
                else:
                    self.p.box((*xy, h / 2), (0.02, 0.02, h / 2), yaw, rgb)

    def table(self, c, yaw, w, d, h, rgb):
        self.block(c, yaw, (0, 0, h - 0.02), (w / 2, d / 2, 0.02), rgb)
        self.legs(c, yaw, w, d, h - 0.04, rgb)

    def chair(self, c, yaw, rgb):
        """Seat at 0.45 m facing +x of its frame, backrest behind."""
        s = 0.22
        self.block(c, yaw, (0, 0, 0.45), (s, s, 0.02), rgb)
        self.legs(c, yaw, 2 * s, 2 * s, 0.43, rgb, inset=0.03)
        self.block(c, yaw, (-s + 0.02, 0, 0.7), (0.02, s, 0.23), rgb)

    def sofa(self, c, yaw, w, rgb):
        d = 0.9
        self.block(c, yaw, (0.05, 0, 0.21), (d / 2 - 0.05, w / 2 - 0.2, 0.21), rgb)
        self.block(c, yaw, (-d / 2 + 0.1, 0, 0.4), (0.1, w / 2, 0.4), rgb)
        for sy in (-1, 1):
            self.block(c, yaw, (0, sy * (w / 2 - 0.1), 0.3), (d / 2, 0.1, 0.3), rgb)

    def bed(self, c, yaw, w, length, rgb):
        self.block(c, yaw, (0, 0, 0.25), (length / 2, w / 2, 0.25), rgb)
        self.block(c, yaw, (-length / 2 - 0.04, 0, 0.5), (0.04, w / 2, 0.5), (0.45, 0.3, 0.2))

    def cabinet(self, c, yaw, w, d, h, rgb):
        self.block(c, yaw, (0, 0, h / 2), (d / 2, w / 2, h / 2), rgb)


_WOOD = ((0.55, 0.38, 0.22), (0.7, 0.55, 0.35), (0.4, 0.27, 0.16), (0.8, 0.75, 0.65))
_FABRIC = ((0.3, 0.35, 0.5), (0.6, 0.2, 0.2), (0.45, 0.5, 0.35), (0.7, 0.65, 0.55), (0.25, 0.25, 0.28))
_PANEL = ((0.9, 0.9, 0.88), (0.6, 0.62, 0.65), (0.35, 0.36, 0.38))


def _pick(rng, palette):
    return np.clip(np.asarray(palette[rng.integers(len(palette))]) + rng.uniform(-0.04, 0.04, 3), 0, 1)


def _overlap(a, b, margin=0.1):
    return not (a[1] + margin <= b[0] or b[1] + margin <= a[0] or a[3] + margin <= b[2] or b[3] + margin <= a[2])


def _room_items(rng, kind):
    """(name, footprint depth along the item's +x, width, against a wall) of a room's furniture."""
    w = lambda lo, hi: float(rng.uniform(lo, hi))
    items = {
        "bedroom": [("bed", 2.0, w(1.0, 1.6), True), ("cabinet", 0.6, w(1.0, 1.6), True),
                    ("nightstand", 0.4, 0.45, True)],
        "living": [("sofa", 0.9, w(1.6, 2.2), True), ("coffee", w(0.5, 0.7), w(0.9, 1.2), False),
                   ("lowcab", 0.45, w(1.2, 1.8), True), ("chair", 0.5, 0.5, False)],
        "dining": [("dining", w(0.8, 1.0), w(1.2, 1.8), False), ("cabinet", 0.45, w(0.8, 1.2), True)],
        "office": [("desk", 0.7, w(1.2, 1.6), True), ("shelf", 0.35, w(0.8, 1.2), True), ("chair", 0.5, 0.5, False)],
        "kitchen": [("counter", 0.6, w(1.8, 2.6), True), ("dining", 0.8, w(0.9, 1.2), False)],
    }
    return items[kind]


def _build(f: _Furnisher, name, c, yaw, depth, width):
    rng = f.rng
    if name == "bed":
        f.bed(c, yaw, width, depth, _pick(rng, _FABRIC))
    elif name in ("cabinet", "nightstand", "lowcab", "shelf", "counter"):
        h = {"cabinet": rng.uniform(0.8, 2.0), "nightstand": 0.55, "lowcab": 0.5, "shelf": rng.uniform(1.5, 2.0),
             "counter": 0.9}[name]
        f.cabinet(c, yaw, width, depth, h, _pick(rng, _PANEL + _WOOD))
    elif name == "sofa":
        f.sofa(c, yaw, width, _pick(rng, _FABRIC))
    elif name == "chair":
        f.chair(c, yaw, _pick(rng, _WOOD))
    elif name in ("coffee", "desk"):
        f.table(c, yaw, depth, width, 0.42 if name == "coffee" else 0.75, _pick(rng, _WOOD))
    elif name == "dining":
        rgb = _pick(rng, _WOOD)
        f.table(c, yaw, depth, width, 0.74, rgb)
        n = max(1, int(width // 0.6))
        for k in range(n):
            off = (k - (n - 1) / 2) * width / n
            for side in (-1, 1):
                if rng.random() < 0.85:
                    xy = np.asarray(c) + _rot(yaw, (side * (depth / 2 + 0.15), off))
                    f.chair(xy, yaw + (np.pi if side > 0 else 0.0) + rng.normal(0, 0.15), rgb)


def _furnish(p: Parts, rng, room, kind, keep_out, t, sizes):
    """Places ``kind``'s items in ``room`` = (x0, x1, y0, y1) avoiding ``keep_out`` rectangles; items
    that would overflow the padded ``sizes`` are left out."""
    x0, x1, y0, y1 = room[0] + t, room[1] - t, room[2] + t, room[3] - t
    taken = list(keep_out)
    for name, depth, width, wall in _room_items(rng, kind):
        for _ in range(30):
            yaw = rng.integers(4) * np.pi / 2
            ex, ey = (depth, width) if yaw % np.pi == 0 else (width, depth)
            grow = 0.6 if name == "dining" else 0.0  # chairs around the table
            ex, ey = ex + 2 * grow * (yaw % np.pi == 0), ey + 2 * grow * (yaw % np.pi != 0)
            if ex > x1 - x0 - 0.1 or ey > y1 - y0 - 0.1:
                continue
            cx, cy = rng.uniform(x0 + ex / 2, x1 - ex / 2), rng.uniform(y0 + ey / 2, y1 - ey / 2)
            if wall:  # back against the wall the item faces away from
                back = -_rot(yaw, (1.0, 0.0))
                if abs(back[0]) > 0.5:
                    cx = x0 + ex / 2 if back[0] < 0 else x1 - ex / 2
                else:
                    cy = y0 + ey / 2 if back[1] < 0 else y1 - ey / 2
            rect = (cx - ex / 2, cx + ex / 2, cy - ey / 2, cy + ey / 2)
            if any(_overlap(rect, r) for r in taken):
                continue
            item = Parts()
            _build(_Furnisher(item, rng), name, (cx, cy), yaw, depth, width)
            if all(a + b <= c for a, b, c in zip(p.counts, item.counts, sizes)):
                taken.append(rect)
                p.boxes += item.boxes
                p.cylinders += item.cylinders
            break


def _wall(p: Parts, a, b, doors, cfg: HomeConfig, rgb):
    """Axis-aligned wall from ``a`` to ``b`` with door gaps (centre offset along the wall, width)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = float(np.linalg.norm(b - a))
    axis = (b - a) / length
    h, t = cfg.wall_height, cfg.wall_thickness
    cuts = [0.0] + [x for s, w in sorted(doors) for x in (s - w / 2, s + w / 2)] + [length]
    for s0, s1 in zip(cuts[::2], cuts[1::2]):
        if s1 - s0 > 1e-3:
            mid = a + axis * (s0 + s1) / 2
            half = ((s1 - s0) / 2, t / 2) if axis[0] else (t / 2, (s1 - s0) / 2)
            p.box((*mid, h / 2), (*half, h / 2), 0.0, rgb)
    for s, w in doors:  # lintel over the door
        mid = a + axis * s
        half = (w / 2, t / 2) if axis[0] else (t / 2, w / 2)
        p.box((*mid, (h + cfg.door_height) / 2), (*half, (h - cfg.door_height) / 2), 0.0, rgb)


def _split(rng, lo, hi, cfg: HomeConfig):
    """Room boundaries along [lo, hi]."""
    edges = [lo]
    while hi - edges[-1] > cfg.room[1]:
        edges.append(edges[-1] + rng.uniform(*cfg.room))
    if hi - edges[-1] < 2.5 and len(edges) > 1:
        edges.pop()
    return edges + [hi]


def home(rng: np.random.Generator, cfg: HomeConfig) -> Scene:
    """Rooms on both sides of a corridor along x, doors to the corridor and between some rooms."""
    p = Parts()
    length, width, cw = rng.uniform(*cfg.length), rng.uniform(*cfg.width), rng.uniform(*cfg.corridor)
    x0, x1, y0, y1 = -length / 2, length / 2, -width / 2, width / 2
    yc = rng.uniform(y0 + 3 + cw / 2, y1 - 3 - cw / 2)
    wall_rgb = np.clip(np.array([0.86, 0.85, 0.8]) + rng.uniform(-0.05, 0.03, 3), 0, 1)
    for a, b in (((x0, y0), (x1, y0)), ((x0, y1), (x1, y1)), ((x0, y0), (x0, y1)), ((x1, y0), (x1, y1))):
        _wall(p, a, b, [], cfg, wall_rgb)
    rooms = []
    for side, (ya, yb) in ((1, (yc + cw / 2, y1)), (-1, (y0, yc - cw / 2))):
        edges = _split(rng, x0, x1, cfg)
        wall_y = ya if side > 0 else yb
        doors = []
        for ra, rb in zip(edges[:-1], edges[1:]):
            w = rng.uniform(*cfg.door)
            doors.append((rng.uniform(ra + 0.3 + w / 2, rb - 0.3 - w / 2) - x0, w))
        _wall(p, (x0, wall_y), (x1, wall_y), doors, cfg, wall_rgb)
        side_doors = {}
        for e in edges[1:-1]:
            d = []
            if rng.random() < cfg.side_door:
                w = rng.uniform(*cfg.door)
                d = [(rng.uniform(0.3 + w / 2, yb - ya - 0.3 - w / 2), w)]
            _wall(p, (e, ya), (e, yb), d, cfg, wall_rgb)
            side_doors[e] = [(ya + s, w) for s, w in d]
        for k, (ra, rb) in enumerate(zip(edges[:-1], edges[1:])):
            s, w = doors[k]
            keep = [(x0 + s - w / 2 - 0.2, x0 + s + w / 2 + 0.2, wall_y - 1.0, wall_y + 1.0)]
            for e in (ra, rb):
                keep += [(e - 1.0, e + 1.0, c - w / 2 - 0.2, c + w / 2 + 0.2) for c, w in side_doors.get(e, [])]
            rooms.append(((ra, rb, ya, yb), keep))
    kinds = ("bedroom", "living", "dining", "office", "kitchen")
    for room, keep in rooms:
        _furnish(p, rng, room, kinds[rng.integers(len(kinds))], keep, cfg.wall_thickness / 2, cfg.sizes)
    wood = np.array([0.62, 0.5, 0.38]) + rng.uniform(-0.05, 0.05, 3)
    return p.scene((x0, x1, y0, y1), cfg.sizes, floor_rgb=[wood, wood * 0.88])


# --- entry points ---------------------------------------------------------------------------

def generate(family: str, seed: int, n_episodes: int = 100, grid: GridConfig = GridConfig(),
             config=None, distance: tuple[float, float] | None = None) -> tuple[Scene, ep.Episodes]:
    """Scene ``family`` number ``seed`` and ``n_episodes`` reachable start/goal pairs
    (start-goal distance in ``distance``, default the family's)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown scene family {family!r}; known: {', '.join(FAMILIES)}, usd:PATH, mesh:PATH")
    cfg = config or FAMILIES[family]
    rng = _rng(family, seed)
    scene = (home if isinstance(cfg, HomeConfig) else cluttered)(rng, cfg)
    return scene, ep.sample(occupancy(scene, grid), rng, n_episodes, *(distance or cfg.distance),
                            clearance=partial(footprint_clearance, scene, band=grid.band))


def _family_scene(family: str, seed: int, n_episodes: int, grid: GridConfig, opts: dict, spec: str):
    if "episodes" not in opts:
        return generate(family, seed, n_episodes, grid, distance=_distance(spec, opts))
    if "distance" in opts:
        raise ValueError(f"scene spec {spec!r}: options episodes and distance exclude each other")
    pairs = ep.read_pairs(opts["episodes"])
    scene, _ = generate(family, seed, 1, grid)
    return scene, ep.from_pairs(pairs, occupancy(scene, grid))


_OPTIONS = {"usd": {"episodes", "seed", "up", "meters_per_unit", "distance"},
            "mesh": {"episodes", "seed", "up", "scale", "distance"}, "family": {"distance", "episodes"}}


def _distance(spec: str, opts: dict[str, str]) -> tuple[float, float] | None:
    if "distance" not in opts:
        return None
    lo, sep, hi = opts["distance"].partition("-")
    try:
        rng = (float(lo), float(hi))
    except ValueError:
        rng = None
    if not sep or rng is None or not 0 <= rng[0] < rng[1]:
        raise ValueError(f"scene option distance={opts['distance']!r} in {spec!r} is not MIN-MAX metres")
    return rng


def _options(kind: str, spec: str) -> tuple[str, dict[str, str]]:
    path, _, query = spec.partition("?")
    opts = {}
    for item in filter(None, query.split("&")):
        key, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"scene option {item!r} in {spec!r} is not key=value")
        if key not in _OPTIONS[kind]:
            raise ValueError(f"unknown {kind} scene option {key!r} in {spec!r}; known: {', '.join(sorted(_OPTIONS[kind]))}")
        opts[key] = value
    return path, opts


def _imported(scene: Scene, opts, n_episodes, grid, distance=(3.0, 15.0)):
    g = occupancy(scene, grid)
    if "episodes" in opts:
        return scene, ep.from_pairs(ep.read_pairs(opts["episodes"]), g)
    return scene, ep.sample(g, np.random.default_rng(int(opts.get("seed", 0))), n_episodes,
                            *(_distance("", opts) or distance),
                            clearance=partial(footprint_clearance, scene, band=grid.band))


def make_scene(spec: str, n_episodes: int = 100, sizes=None, grid: GridConfig = GridConfig()
               ) -> tuple[Scene, ep.Episodes]:
    """``(Scene, Episodes)`` of ``FAMILY:SEED``, ``usd:PATH[?opts]`` or ``mesh:PATH[?opts]`` (module doc);
    ``sizes`` pads to (boxes, cylinders, triangles)."""
    kind, sep, rest = spec.partition(":")
    if not sep or not rest:
        raise ValueError(f"scene spec {spec!r} is not FAMILY:SEED, usd:PATH or mesh:PATH")
    if kind in ("usd", "mesh"):
        path, opts = _options(kind, rest)
        _distance(spec, opts)  # a bad range fails before the file is read
        if kind == "usd":
            from mjx_envs.scene.usd import load_usd
            mpu = opts.get("meters_per_unit")
            scene = load_usd(path, meters_per_unit=None if mpu is None else float(mpu), up=opts.get("up"))
        else:
            from mjx_envs.scene.mesh import load_mesh
            scene = load_mesh(path, scale=float(opts.get("scale", 1.0)), up=opts.get("up", "z"))
        scene, eps = _imported(scene, opts, n_episodes, grid)
    else:
        number, opts = _options("family", rest)
        try:
            seed = int(number)
        except ValueError:
            raise ValueError(f"scene spec {spec!r}: seed {number!r} is not an integer") from None
        scene, eps = _family_scene(kind, seed, n_episodes, grid, opts, spec)
    return (scene if sizes is None else pad_scene(scene, sizes)), eps
