"""Free-space occupancy grid of a scene and geodesic distances on it (NumPy / SciPy).

Cell ``[i, j]`` covers ``x in origin_x + [i, i + 1) * resolution`` and likewise y (the
layout ``expert.plan`` takes). A cell is ``occupied`` when a box or cylinder whose height
range meets the robot's band ``(band_lo, band_hi)`` touches it (conservatively: footprints
grown by half a cell diagonal), or when it lies outside the scene's bounds. Triangles are
visual only: imported meshes carry collision boxes (see ``mesh.collision_boxes``) that
stand for them here too. ``inflated`` cells are within ``radius`` of an occupied one;
the robot's centre may go where neither holds. Geodesic distance fields are shortest
8-connected paths (diagonal steps sqrt(2) cells long, no corner cutting) over free cells;
``path_lengths`` tightens such a path into an any-angle one (the episodes' SPL reference).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp
from flax import struct
from scipy.sparse.csgraph import dijkstra


@dataclasses.dataclass(frozen=True)
class GridConfig:
    resolution: float = 0.1  # m per cell
    band: tuple[float, float] = (0.02, 0.5)  # obstacle heights the base sweeps, m (lower: floor-level clutter)
    radius: float = 0.3  # robot radius used to inflate obstacles, m
    margin: float = 0.5  # grid extent beyond the scene's bounds, m


@struct.dataclass
class Grid:
    occupied: np.ndarray  # (NX, NY) bool
    inflated: np.ndarray  # (NX, NY) bool: within the robot radius of an occupied cell
    origin: np.ndarray  # (2,) world (x, y) of cell [0, 0]'s lower corner
    resolution: float = struct.field(pytree_node=False)

    @property
    def free(self) -> np.ndarray:
        return ~self.inflated

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (NX,) and y (NY,) of cell centres."""
        nx, ny = self.occupied.shape
        return (self.origin[0] + (np.arange(nx) + 0.5) * self.resolution,
                self.origin[1] + (np.arange(ny) + 0.5) * self.resolution)

    def cell(self, xy) -> np.ndarray:
        """Integer cell indices (..., 2) of world points (clipped to the grid)."""
        ij = np.floor((np.asarray(xy, np.float64) - self.origin) / self.resolution).astype(np.int64)
        return np.clip(ij, 0, np.asarray(self.occupied.shape) - 1)

    def is_free(self, xy) -> np.ndarray:
        ij = self.cell(xy)
        return self.free[ij[..., 0], ij[..., 1]]


def _cells(bounds, cfg: GridConfig):
    x0, x1, y0, y1 = (float(b) for b in bounds)
    m, r = cfg.margin, cfg.resolution
    nx, ny = int(np.ceil((x1 - x0 + 2 * m) / r)), int(np.ceil((y1 - y0 + 2 * m) / r))
    origin = np.array([x0 - m, y0 - m])
    return origin, nx, ny


def _in_band(zc, half, band) -> np.ndarray:
    return (zc - half < band[1]) & (zc + half > band[0])


def _mark_boxes(occ, origin, res, pos, half, yaw, grow):
    xs = origin[0] + (np.arange(occ.shape[0]) + 0.5) * res
    ys = origin[1] + (np.arange(occ.shape[1]) + 0.5) * res
    for (px, py), (hx, hy), a in zip(pos, half, yaw):
        c, s = np.cos(a), np.sin(a)
        ext = abs(c) * hx + abs(s) * hy + grow, abs(s) * hx + abs(c) * hy + grow
        i = np.nonzero(np.abs(xs - px) <= ext[0])[0]
        j = np.nonzero(np.abs(ys - py) <= ext[1])[0]
        if not (len(i) and len(j)):
            continue
        dx, dy = xs[i, None] - px, ys[None, j] - py
        lx, ly = np.abs(c * dx + s * dy) - hx, np.abs(c * dy - s * dx) - hy
        dist = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
        occ[np.ix_(i, j)] |= dist <= grow


def occupancy(scene, cfg: GridConfig = GridConfig()) -> Grid:
    """The occupancy grid of one scene (NumPy leaves or JAX arrays, unbatched)."""
    g = lambda a: np.asarray(a, np.float64)
    bounds = g(scene.bounds)
    origin, nx, ny = _cells(bounds, cfg)
    res, grow = cfg.resolution, cfg.resolution * np.sqrt(0.5)
    occ = np.zeros((nx, ny), bool)
    keep = np.asarray(scene.box_valid) & _in_band(g(scene.box_pos)[:, 2], g(scene.box_half)[:, 2], cfg.band)
    _mark_boxes(occ, origin, res, g(scene.box_pos)[keep, :2], g(scene.box_half)[keep, :2], g(scene.box_yaw)[keep], grow)
    keep = np.asarray(scene.cyl_valid) & _in_band(g(scene.cyl_pos)[:, 2], g(scene.cyl_half_height), cfg.band)
    _mark_discs(occ, origin, res, g(scene.cyl_pos)[keep, :2], g(scene.cyl_radius)[keep] + grow)
    xs = origin[0] + (np.arange(nx) + 0.5) * res
    ys = origin[1] + (np.arange(ny) + 0.5) * res
    inside = ((xs >= bounds[0]) & (xs <= bounds[1]))[:, None] & ((ys >= bounds[2]) & (ys <= bounds[3]))[None]
    occ |= ~inside
    clearance = ndi.distance_transform_edt(~occ) * res
    return Grid(occupied=occ, inflated=clearance <= cfg.radius, origin=origin, resolution=res)


def footprint_clearance(scene, points, band: tuple[float, float] = GridConfig.band) -> np.ndarray:
    """Exact distance (P,) in metres from world points (P, 2) to the nearest footprint of a box
    or cylinder whose height range meets ``band``, or to the scene's bounds (0 inside a footprint)."""
    g = lambda a: np.asarray(a, np.float64)
    pts = np.atleast_2d(g(points))
    x0, x1, y0, y1 = g(scene.bounds)
    out = np.minimum.reduce([pts[:, 0] - x0, x1 - pts[:, 0], pts[:, 1] - y0, y1 - pts[:, 1]]).clip(min=0)
    keep = np.asarray(scene.box_valid) & _in_band(g(scene.box_pos)[:, 2], g(scene.box_half)[:, 2], band)
    if keep.any():
        pos, half, yaw = g(scene.box_pos)[keep, :2], g(scene.box_half)[keep, :2], g(scene.box_yaw)[keep]
        c, s = np.cos(yaw), np.sin(yaw)
        d = pts[:, None] - pos[None]
        lx = np.abs(c * d[..., 0] + s * d[..., 1]) - half[:, 0]
        ly = np.abs(c * d[..., 1] - s * d[..., 0]) - half[:, 1]
        out = np.minimum(out, np.hypot(np.maximum(lx, 0), np.maximum(ly, 0)).min(1))
    keep = np.asarray(scene.cyl_valid) & _in_band(g(scene.cyl_pos)[:, 2], g(scene.cyl_half_height), band)
    if keep.any():
        d = np.linalg.norm(pts[:, None] - g(scene.cyl_pos)[keep, :2][None], axis=-1) - g(scene.cyl_radius)[keep]
        out = np.minimum(out, d.clip(min=0).min(1))
    return out


def _mark_discs(occ, origin, res, centres, radii):
    """Marks cells whose centres lie within ``radii`` of ``centres``."""
    xs = origin[0] + (np.arange(occ.shape[0]) + 0.5) * res
    ys = origin[1] + (np.arange(occ.shape[1]) + 0.5) * res
    for (px, py), rr in zip(centres, radii):
        i = np.nonzero(np.abs(xs - px) <= rr)[0]
        j = np.nonzero(np.abs(ys - py) <= rr)[0]
        if len(i) and len(j):
            occ[np.ix_(i, j)] |= np.hypot(xs[i, None] - px, ys[None, j] - py) <= rr


def free_graph(free: np.ndarray) -> sp.csr_matrix:
    """8-connected graph of free cells (edge lengths in cells)."""
    nx, ny = free.shape
    idx = np.arange(nx * ny).reshape(nx, ny)
    span = lambda d, n: (slice(0, n - d), slice(d, n)) if d >= 0 else (slice(-d, n), slice(0, n + d))
    rows, cols, w = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        (ia, ib), (ja, jb) = span(di, nx), span(dj, ny)
        ok = free[ia, ja] & free[ib, jb]
        if di and dj:  # no corner cutting
            ok &= free[ia, jb] & free[ib, ja]
        rows.append(idx[ia, ja][ok])
        cols.append(idx[ib, jb][ok])
        w.append(np.full(ok.sum(), np.hypot(di, dj)))
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    return sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))),
                         shape=(nx * ny, nx * ny))


def geodesic(grid: Grid, sources, graph: sp.csr_matrix | None = None) -> np.ndarray:
    """Path lengths (S, NX, NY) in metres from world points ``sources`` (S, 2) over free cells
    (inf where unreachable or when the source's cell is not free)."""
    sources = np.atleast_2d(np.asarray(sources, np.float64))
    ij = grid.cell(sources)
    graph = free_graph(grid.free) if graph is None else graph
    flat = ij[:, 0] * grid.occupied.shape[1] + ij[:, 1]
    dist = dijkstra(graph, indices=flat) * grid.resolution
    dist[~grid.free.ravel()[flat]] = np.inf
    dist[:, ~grid.free.ravel()] = np.inf
    return dist.reshape(len(sources), *grid.occupied.shape)


def visible(grid: Grid, a, b) -> bool:
    """Whether the segment from world point a to b stays on free cells (sampled every quarter cell)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    n = int(np.ceil(np.linalg.norm(b - a) / (0.25 * grid.resolution))) + 1
    ij = np.floor((a + np.linspace(0.0, 1.0, n)[:, None] * (b - a) - grid.origin) / grid.resolution).astype(np.int64)
    inside = np.all((ij >= 0) & (ij < np.asarray(grid.occupied.shape)), axis=-1)
    return bool(inside.all() and grid.free[ij[:, 0], ij[:, 1]].all())


def path_lengths(grid: Grid, start, goals, graph: sp.csr_matrix | None = None) -> np.ndarray:
    """Free-space path lengths (G,) in metres from world point ``start`` (2,) to ``goals`` (G, 2).

    The 8-connected grid path (up to ~8 % longer than the true shortest path) with its ends
    moved to the exact points, then string-pulled: a waypoint is dropped whenever the segment
    that skips it stays on free cells. inf where a goal is unreachable.
    """
    start, goals = np.asarray(start, np.float64)[:2], np.atleast_2d(np.asarray(goals, np.float64))
    graph = free_graph(grid.free) if graph is None else graph
    ny = grid.occupied.shape[1]
    si = grid.cell(start)
    _, pred = dijkstra(graph, indices=si[0] * ny + si[1], return_predecessors=True)
    xs, ys = grid.centres()
    out = np.full(len(goals), np.inf)
    for k, g in enumerate(goals):
        gi = grid.cell(g)
        node, cells = gi[0] * ny + gi[1], []
        if not (grid.free[tuple(si)] and grid.free[tuple(gi)]):
            continue
        while node >= 0:
            cells.append(node)
            node = pred[node]
        if cells[-1] != si[0] * ny + si[1]:
            continue  # unreachable
        mid = [(xs[c // ny], ys[c % ny]) for c in cells[::-1][1:-1]]
        pts = np.asarray([start, *mid, g])
        out[k] = _pulled_length(grid, pts)
    return out


def _pulled_length(grid: Grid, pts: np.ndarray) -> float:
    i, length = 0, 0.0
    while i < len(pts) - 1:
        j = i + 1
        while j + 1 < len(pts) and visible(grid, pts[i], pts[j + 1]):
            j += 1
        length += float(np.linalg.norm(pts[j] - pts[i]))
        i = j
    return length


def largest_component(free: np.ndarray) -> np.ndarray:
    """Mask of the largest 8-connected component of ``free`` (all False when nothing is free)."""
    labels, n = ndi.label(free, structure=np.ones((3, 3), bool))
    if n == 0:
        return np.zeros_like(free)
    sizes = np.bincount(labels.ravel())[1:]
    return labels == 1 + int(np.argmax(sizes))
