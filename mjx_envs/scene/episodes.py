"""Point-goal episodes: NavDP's ``*_start_goal_pairs.npy`` files and reachable pairs on the grid.

NavDP's format is an (N, 5) float64 array of rows ``[sx, sy, gx, gy, yaw]`` (start, goal,
start heading). ``Episodes`` adds the geodesic length of each pair (the 8-connected grid path
over free cells, string-pulled into an any-angle one: ``grid.path_lengths``; metres; nan
where no grid was given).
"""
from __future__ import annotations

import pathlib

import numpy as np
from flax import struct

from mjx_envs.scene.grid import Grid, free_graph, geodesic, largest_component, path_lengths

SUFFIX = "_pointgoal_start_goal_pairs.npy"
BASE = (0.1, 0.25)  # the base's capsule: axis half-length and radius, m (mjx_envs.robot.RobotSpec)
_HEADINGS = np.linspace(-np.pi, np.pi, 16, endpoint=False)


class NoReachableEpisode(ValueError):
    """No start/goal pair satisfies the constraints on the free-space grid."""


@struct.dataclass
class Episodes:
    start: np.ndarray  # (N, 3) x, y, yaw
    goal: np.ndarray  # (N, 2)
    geodesic: np.ndarray  # (N,) m

    def __len__(self) -> int:
        return self.start.shape[-2]

    def pairs(self) -> np.ndarray:
        """NavDP rows (N, 5) ``[sx, sy, gx, gy, yaw]``, float64."""
        s, g = np.asarray(self.start, np.float64), np.asarray(self.goal, np.float64)
        return np.concatenate([s[:, :2], g, s[:, 2:]], -1)


def read_pairs(path) -> np.ndarray:
    """A NavDP start/goal file as an (N, 5) float64 array (clear errors on anything else)."""
    path = pathlib.Path(path)
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read start/goal pairs from {path}: {e}") from e
    if not isinstance(a, np.ndarray):
        raise ValueError(f"{path}: expected one .npy array of start/goal pairs, got a {type(a).__name__}")
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{path}: start/goal pairs must be floating point (NavDP writes float64), got {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 5 or a.shape[0] == 0:
        raise ValueError(f"{path}: expected an (N, 5) array [sx, sy, gx, gy, yaw], got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: non-finite start/goal values")
    return a.astype(np.float64)


def write_pairs(path, episodes: Episodes | np.ndarray) -> pathlib.Path:
    """Writes NavDP's (N, 5) float64 file; returns the path."""
    a = episodes.pairs() if isinstance(episodes, Episodes) else np.asarray(episodes, np.float64)
    if a.ndim != 2 or a.shape[1] != 5:
        raise ValueError(f"expected (N, 5) pairs, got {a.shape}")
    path = pathlib.Path(path)
    np.save(path, a)
    return path


def from_pairs(pairs, grid: Grid | None = None) -> Episodes:
    """Episodes of NavDP rows, with geodesic lengths when ``grid`` is given."""
    a = np.asarray(pairs, np.float64)
    start, goal = np.concatenate([a[:, :2], a[:, 4:5]], -1), a[:, 2:4]
    geo = np.full(len(a), np.nan)
    if grid is not None:
        graph = free_graph(grid.free)
        for k, (s, g) in enumerate(zip(start, goal)):
            geo[k] = path_lengths(grid, s[:2], g[None], graph)[0]
        bad = np.flatnonzero(~np.isfinite(geo))
        if len(bad):
            raise NoReachableEpisode(f"start/goal pairs {', '.join(map(str, bad[:10]))}"
                                     f"{' ...' if len(bad) > 10 else ''}: goal not reachable from start "
                                     "on the free-space grid")
    f = np.float32
    return Episodes(start=start.astype(f), goal=goal.astype(f), geodesic=geo.astype(f))


def sample(grid: Grid, rng: np.random.Generator, n: int, min_dist: float, max_dist: float,
           goals_per_start: int = 4, max_tries: int = 50, clearance=None, base=BASE,
           margin: float = 0.02) -> Episodes:
    """``n`` pairs with Euclidean start-goal distance in [min_dist, max_dist], both on the largest
    free component, goal reachable from start; headings uniform.

    ``clearance``: world points (P, 2) -> metres to the nearest obstacle (`grid.footprint_clearance`).
    With it, the base (capsule ``base``) must clear every obstacle by ``margin`` at the start: a
    start where it fits at none of 16 headings is skipped, a heading where it does not fit drawn
    again (a free cell alone leaves the capsule's ends in reach of walls).
    """
    fits = None if clearance is None else lambda xy, yaw: _base_clearance(clearance, xy, yaw, base) >= base[1] + margin
    comp = largest_component(grid.free)
    cells = np.argwhere(comp)
    if len(cells) == 0:
        raise NoReachableEpisode("no reachable start/goal: the grid has no free cell "
                                 "(obstacles or bounds cover the whole scene)")
    graph = free_graph(grid.free)
    xs, ys = grid.centres()
    starts, goals, geo = [], [], []
    tries = 0
    while len(starts) < n:
        if tries >= max_tries:
            raise NoReachableEpisode(
                f"no reachable start/goal: found {len(starts)} of {n} pairs {min_dist}-{max_dist} m apart "
                f"after {max_tries} starts (largest free region {len(cells)} cells)")
        tries += 1
        si, sj = cells[rng.integers(len(cells))]
        s = np.array([xs[si], ys[sj]])
        if fits is not None and not fits(s, _HEADINGS).any():
            continue
        dist = geodesic(grid, s[None], graph)[0]
        eu = np.hypot(xs[:, None] - s[0], ys[None, :] - s[1])
        ok = np.argwhere(np.isfinite(dist) & (eu >= min_dist) & (eu <= max_dist))
        if len(ok) == 0:
            continue
        tries = 0
        k = min(goals_per_start, n - len(starts), len(ok))  # a start may have fewer goals in range
        picked = [(xs[gi], ys[gj]) for gi, gj in ok[rng.choice(len(ok), k, replace=False)]]
        starts += [s] * len(picked)
        goals += picked
        geo += list(path_lengths(grid, s, picked, graph))
    yaw = rng.uniform(-np.pi, np.pi, n)
    if fits is not None:
        yaw = np.array([_fitting_heading(fits, s, y, rng) for s, y in zip(starts, yaw)])
    f = np.float32
    return Episodes(start=np.concatenate([np.asarray(starts), yaw[:, None]], -1).astype(f),
                    goal=np.asarray(goals, f), geodesic=np.asarray(geo, f))


def _base_clearance(clearance, xy, yaw, base) -> np.ndarray:
    """Distance from the capsule axis at ``xy`` and headings ``yaw`` (H,) to the obstacles (H,),
    the axis sampled every 2.5 cm (so it errs by at most 1.25 cm)."""
    yaw = np.atleast_1d(yaw)
    t = np.linspace(-base[0], base[0], int(np.ceil(2 * base[0] / 0.025)) + 1)
    pts = xy + t[None, :, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)[:, None]
    return clearance(pts.reshape(-1, 2)).reshape(len(yaw), -1).min(1)


def _fitting_heading(fits, xy, yaw: float, rng, tries: int = 32) -> float:
    """``yaw`` if the base fits there, else a redrawn uniform one that fits (after ``tries`` draws,
    the first of 16 even headings that does: `sample` keeps only starts with one)."""
    for _ in range(tries):
        if fits(xy, yaw)[0]:
            return yaw
        yaw = rng.uniform(-np.pi, np.pi)
    return float(_HEADINGS[np.argmax(fits(xy, _HEADINGS))])


def stack_episodes(items: list[Episodes]) -> Episodes:
    """Episodes of several scenes (same N) with a leading scene axis."""
    return Episodes(*(np.stack([getattr(e, k) for e in items]) for k in ("start", "goal", "geodesic")))
