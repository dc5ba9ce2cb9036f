"""Triangle-mesh obstacles: ``mesh:PATH`` through trimesh, and the collision stand-ins of meshes.

Triangles are ray-cast exactly and never collided with. For physics and the grid each
imported scene gets invisible, axis-aligned collision boxes (``collision_boxes``): every
triangle part whose height meets the robot's band ``(lo, hi)`` is rasterised conservatively
onto an xy grid of ``resolution`` (triangles are bisected until their xy edges are shorter
than a cell, each piece marks every cell its bounding box touches), and the occupied cells
are merged greedily into rectangles, each a box from the floor to ``hi``. So any visible
surface point below the robot's height lies inside a collision box (the test suite checks
this); the price is up to one cell of extra clearance. Triangles are stored in Morton order
of their centroids so that consecutive groups are compact for the camera's culling.
"""
from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from mjx_envs.scene.core import Parts, Scene
from mjx_envs.scene.grid import GridConfig

DEFAULT_RGB = (0.62, 0.6, 0.56)


@dataclasses.dataclass(frozen=True)
class ImportConfig:
    grid: GridConfig = GridConfig()  # band and resolution of the collision boxes
    segments: int = 32  # tessellation of round primitives that are not upright
    margin: float = 0.2  # m added around the geometry's xy bounds


def y_up_to_z_up(points: np.ndarray) -> np.ndarray:
    """+90 degrees about x: (x, y, z) -> (x, -z, y)."""
    p = np.asarray(points)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], -1)


def _bisect(tri: np.ndarray, size: float, band) -> np.ndarray:
    """Pieces of ``tri`` (N, 3, 3) meeting the z band, split until xy edges are <= ``size``."""
    out = []
    while len(tri):
        z = tri[..., 2]
        tri = tri[(z.min(1) < band[1]) & (z.max(1) > band[0])]
        edge = np.linalg.norm(tri[:, [1, 2, 0], :2] - tri[:, :, :2], axis=-1)  # edge k: vertex k -> k+1
        long = edge.max(1) > size
        out.append(tri[~long])
        tri, edge = tri[long], edge[long]
        k = edge.argmax(1)
        a = tri[np.arange(len(tri)), k]
        b = tri[np.arange(len(tri)), (k + 1) % 3]
        c = tri[np.arange(len(tri)), (k + 2) % 3]
        m = 0.5 * (a + b)
        tri = np.concatenate([np.stack([a, m, c], 1), np.stack([m, b, c], 1)])
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def footprint(tri: np.ndarray, origin, shape, resolution: float, band) -> np.ndarray:
    """Boolean (NX, NY) grid of cells touched by triangle parts inside the z band."""
    occ = np.zeros(shape, bool)
    pieces = _bisect(np.asarray(tri, np.float64), resolution, band)
    if len(pieces):
        lo = np.floor((pieces[..., :2].min(1) - origin) / resolution).astype(np.int64)
        hi = np.floor((pieces[..., :2].max(1) - origin) / resolution).astype(np.int64)
        lo, hi = np.clip(lo, 0, np.asarray(shape) - 1), np.clip(hi, 0, np.asarray(shape) - 1)
        for i in (lo[:, 0], hi[:, 0]):
            for j in (lo[:, 1], hi[:, 1]):
                occ[i, j] = True
    return occ


def rectangles(occ: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Greedy cover of True cells by rectangles (i0, i1, j0, j1), inclusive, runs along j merged over i."""
    out, open_ = [], {}
    for i in range(occ.shape[0] + 1):
        runs = set()
        if i < occ.shape[0]:
            row = np.concatenate([[False], occ[i], [False]])
            d = np.diff(row.astype(np.int8))
            runs = set(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0] - 1))
        for run in list(open_):
            if run not in runs:
                out.append((open_.pop(run), i - 1, *run))
        for run in runs:
            open_.setdefault(run, i)
    return out


def collision_boxes(tri: np.ndarray, cfg: ImportConfig = ImportConfig()):
    """Centres (B, 3) and half extents (B, 3) of axis-aligned boxes covering ``tri``'s parts in the band."""
    g = cfg.grid
    tri = np.asarray(tri, np.float64).reshape(-1, 3, 3)
    if len(tri) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    origin = tri[..., :2].reshape(-1, 2).min(0) - g.resolution
    shape = tuple(np.ceil((tri[..., :2].reshape(-1, 2).max(0) - origin) / g.resolution).astype(int) + 2)
    rects = np.asarray(rectangles(footprint(tri, origin, shape, g.resolution, g.band)), np.float64).reshape(-1, 4)
    lo = origin + rects[:, [0, 2]] * g.resolution
    hi = origin + (rects[:, [1, 3]] + 1) * g.resolution
    top = g.band[1]
    centre = np.concatenate([(lo + hi) / 2, np.full((len(rects), 1), top / 2)], 1)
    half = np.concatenate([(hi - lo) / 2, np.full((len(rects), 1), top / 2)], 1)
    return centre, half


def morton_order(tri: np.ndarray) -> np.ndarray:
    """Permutation sorting triangles by the Morton code of their centroids (10 bits per axis)."""
    c = tri.mean(1)
    q = ((c - c.min(0)) / np.maximum(np.ptp(c, 0), 1e-9) * 1023).astype(np.uint64)
    code = np.zeros(len(tri), np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


def assemble(parts: Parts, cfg: ImportConfig = ImportConfig()) -> Scene:
    """Adds collision boxes for ``parts``' triangles, Morton-sorts them, bounds the geometry in xy."""
    tri = np.concatenate([t for t, _ in parts.triangles]) if parts.triangles else np.zeros((0, 3, 3))
    rgb = np.concatenate([r for _, r in parts.triangles]) if parts.triangles else np.zeros((0, 3))
    if len(tri) == 0 and not (parts.boxes or parts.cylinders):
        raise ValueError("the imported scene has no supported visible geometry")
    order = morton_order(tri) if len(tri) else np.zeros(0, int)
    parts.triangles = [(tri[order], rgb[order])] if len(tri) else []
    for c, h in zip(*collision_boxes(tri, cfg)):
        parts.box(c, h, 0.0, DEFAULT_RGB, visible=False)
    pts = [tri.reshape(-1, 3)[:, :2]]
    pts += [b[0][None, :2] + s * np.hypot(*b[1][:2]) for b in parts.boxes for s in (-1, 1)]
    pts += [c[0][None, :2] + s * c[1] for c in parts.cylinders for s in (-1, 1)]
    pts = np.concatenate(pts)
    lo, hi = pts.min(0) - cfg.margin, pts.max(0) + cfg.margin
    return parts.scene((lo[0], hi[0], lo[1], hi[1]))


def load_mesh(path, scale: float = 1.0, up: str = "z", cfg: ImportConfig = ImportConfig()) -> Scene:
    """A mesh file trimesh reads (obj, stl, ply, glb, ...) as static obstacles; ``scale`` is metres per
    file unit and ``up`` the file's up axis (glTF is Y-up by its spec)."""
    import trimesh

    path = pathlib.Path(path)
    if up not in ("y", "z"):
        raise ValueError(f"mesh up axis must be 'y' or 'z', got {up!r}")
    if not path.is_file():
        raise ValueError(f"mesh file {path} does not exist")
    try:
        loaded = trimesh.load(str(path), force="scene")
    except Exception as e:  # trimesh raises many types for bad files
        raise ValueError(f"cannot read mesh {path}: {e}") from e
    parts = Parts()
    for mesh in loaded.dump():
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            continue
        tri = np.asarray(mesh.triangles, np.float64) * scale
        if not np.all(np.isfinite(tri)):
            raise ValueError(f"mesh {path}: non-finite vertex coordinates")
        parts.mesh(y_up_to_z_up(tri) if up == "y" else tri, _face_rgb(mesh))
    try:
        return assemble(parts, cfg)
    except ValueError as e:
        raise ValueError(f"mesh {path}: {e} (no triangles read: an empty, corrupt or unsupported file?)") from None


def _face_rgb(mesh) -> np.ndarray:
    try:
        if mesh.visual.kind in ("face", "vertex"):
            return np.asarray(mesh.visual.face_colors, np.float64)[:, :3] / 255.0
        colour = getattr(mesh.visual.material, "main_color", None)
        if colour is not None:
            return np.broadcast_to(np.asarray(colour, np.float64)[:3] / 255.0, (len(mesh.faces), 3))
    except (AttributeError, ValueError):
        pass
    return np.broadcast_to(np.asarray(DEFAULT_RGB), (len(mesh.faces), 3))
