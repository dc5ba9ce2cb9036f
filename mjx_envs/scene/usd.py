"""USD stages (usd-core) as scenes: ``usd:PATH``.

The stage is composed by USD (references, payloads, which are all loaded, variants) and
walked with instance proxies, so instanced prototypes appear once per instance. World
transforms come from ``UsdGeom.XformCache``; lengths are scaled by the stage's
``metersPerUnit`` and a Y-up stage is turned Z-up by +90 degrees about x
((x, y, z) -> (x, -z, y)). Unauthored ``metersPerUnit`` / ``upAxis`` take USD's fallbacks
(0.01 m, Y) with a warning; ``meters_per_unit`` / ``up`` override both. Invisible prims and
prims of purpose ``guide`` or ``proxy`` are skipped with their subtrees (``render`` and
``default`` geometry is what a final render shows).

Geometry: Mesh (``holeIndices`` dropped; convex polygons fanned, concave ones ear-clipped in their
plane), Cube, Cylinder, Sphere, Capsule; a PointInstancer draws its prototypes' subtrees once per
(unmasked) instance and nowhere else. A Cube whose world transform keeps one axis vertical and
the others horizontal and orthogonal becomes a box with yaw, such a Cylinder with a round cross-section an upright cylinder (both exact
for the camera and the physics); every other primitive is tessellated (``segments``) into
triangles, which the camera casts exactly and collision boxes stand for (``mesh`` module).
Errors: an unreadable stage, a reference, payload or sublayer that does not resolve, non-finite
points, sizes or transforms, and malformed meshes or instancers raise ``ValueError`` naming the
file or prim; other geometry types (Cone, Plane, Points, curves,
NURBS) are skipped with a warning.
Colours: a bound UsdPreviewSurface's ``diffuseColor`` (a textured one is not read), else the
inherited ``displayColor``, else a default grey.
"""
from __future__ import annotations

import pathlib
import warnings

import numpy as np

from mjx_envs.scene.core import Parts, Scene
from mjx_envs.scene.mesh import DEFAULT_RGB, ImportConfig, assemble

_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # row-vector form of (x, y, z) -> (x, -z, y)
_AXES = {"X": (2, 0, 1), "Y": (1, 2, 0), "Z": (0, 1, 2)}  # coordinate order putting a z-axis shape on the axis


def _open(path):
    from pxr import Tf, Usd

    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"USD stage {path} does not exist")
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as e:
        raise ValueError(f"cannot open USD stage {path}: {str(e).strip()}") from e
    if stage is None:
        raise ValueError(f"cannot open USD stage {path}")
    return stage


def _stage_frame(stage, meters_per_unit, up) -> np.ndarray:
    """4x4 row-vector map from stage units and up axis to metres, Z-up."""
    from pxr import UsdGeom

    if meters_per_unit is None:
        if not UsdGeom.StageHasAuthoredMetersPerUnit(stage):
            warnings.warn(f"{stage.GetRootLayer().identifier}: metersPerUnit not authored, using USD's fallback "
                          f"{UsdGeom.GetStageMetersPerUnit(stage)} (override with meters_per_unit)")
        meters_per_unit = UsdGeom.GetStageMetersPerUnit(stage)
    if up is None:
        if not stage.HasAuthoredMetadata("upAxis"):
            warnings.warn(f"{stage.GetRootLayer().identifier}: upAxis not authored, using USD's fallback "
                          f"{UsdGeom.GetStageUpAxis(stage)} (override with up)")
        up = UsdGeom.GetStageUpAxis(stage)
    up = str(up).upper()
    if up not in ("Y", "Z") or not (np.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise ValueError(f"unsupported stage frame: upAxis {up!r}, metersPerUnit {meters_per_unit!r}")
    frame = np.eye(4)
    frame[:3, :3] = meters_per_unit * (_Y_UP if up == "Y" else np.eye(3))
    return frame


def _apply(points, m) -> np.ndarray:
    return points @ m[:3, :3] + m[3, :3]


def _finite(prim, name, value):
    a = np.asarray(value, np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"USD prim {prim.GetPath()}: non-finite {name}")
    return a


def _material_colour(prim):
    """diffuseColor of the UsdPreviewSurface bound to ``prim`` (inherited bindings count), or None
    when no such material is bound or its colour comes from a texture."""
    from pxr import UsdShade

    material = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
    shader = material.ComputeSurfaceSource()[0] if material else None
    if not shader or shader.GetIdAttr().Get() != "UsdPreviewSurface":
        return None
    diffuse = shader.GetInput("diffuseColor")
    if diffuse and diffuse.HasConnectedSource():
        return None
    value = diffuse.Get() if diffuse else None
    return (0.18, 0.18, 0.18) if value is None else value  # unauthored: UsdPreviewSurface's fallback


def _colour(prim) -> np.ndarray:
    """A bound UsdPreviewSurface's diffuseColor (as a renderer shows it), else displayColor
    (constant primvars inherit), else the default."""
    from pxr import UsdGeom

    value = _material_colour(prim)
    if value is None:
        pv = UsdGeom.PrimvarsAPI(prim).FindPrimvarWithInheritance("displayColor")
        flat = pv.ComputeFlattened() if pv and pv.HasValue() else None
        value = flat[0] if flat is not None and len(flat) else None
    if value is None:
        return np.asarray(DEFAULT_RGB)
    return np.clip(np.asarray(value, np.float64), 0.0, 1.0)


def _upright(m, tol: float = 1e-6):
    """(vertical axis index, axis images) when the linear part keeps local axes orthogonal with one
    vertical and two horizontal, else None."""
    a = m[:3, :3]
    gram = a @ a.T
    scale = np.sqrt(np.diag(gram))
    if np.any(scale <= 0) or np.abs(gram - np.diag(np.diag(gram))).max() > tol * scale.max() ** 2:
        return None
    vertical = np.abs(a[:, 2]) >= (1 - tol) * scale
    if vertical.sum() != 1 or np.abs(a[~vertical, 2]).max() > tol * scale.max():
        return None
    return int(np.argmax(vertical)), a, scale


def _ear_clip(p: np.ndarray) -> list[tuple[int, int, int]]:
    """Triangles (vertex indices) of a simple polygon ``p`` (n, 2), counter-clockwise, by ear clipping;
    what is left of a degenerate (self-intersecting) polygon is fanned."""
    idx, out = list(range(len(p))), []

    def cross(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    while len(idx) > 3:
        for j in range(len(idx)):
            a, b, c = idx[j - 1], idx[j], idx[(j + 1) % len(idx)]
            if cross(p[a], p[b], p[c]) <= 0:
                continue  # reflex or collinear corner
            inside = [q for q in idx if q not in (a, b, c) and cross(p[a], p[b], p[q]) >= 0
                      and cross(p[b], p[c], p[q]) >= 0 and cross(p[c], p[a], p[q]) >= 0]
            if not inside:
                out.append((a, b, c))
                idx.pop(j)
                break
        else:
            break
    return out + [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]


def _polygon_triangles(points: np.ndarray) -> list[tuple[int, int, int]]:
    """Triangles of one planar face (n, 3): a fan when it is convex, else ear clipping in its plane."""
    n = len(points)
    if n == 3:
        return [(0, 1, 2)]
    normal = np.cross(points, np.roll(points, -1, 0)).sum(0)  # Newell's normal, |n| = 2 area
    if not np.linalg.norm(normal) > 0:
        return [(0, k, k + 1) for k in range(1, n - 1)]
    normal /= np.linalg.norm(normal)
    u = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    flat = np.stack([points @ u, points @ np.cross(normal, u)], 1)  # counter-clockwise about the normal
    e = np.roll(flat, -1, 0) - flat
    turns = e[:, 0] * np.roll(e, -1, 0)[:, 1] - e[:, 1] * np.roll(e, -1, 0)[:, 0]
    if np.all(turns >= 0):
        return [(0, k, k + 1) for k in range(1, n - 1)]
    return _ear_clip(flat)


def _mesh(prim, m, parts, cfg):
    from pxr import UsdGeom

    mesh = UsdGeom.Mesh(prim)
    points, counts, index = (mesh.GetPointsAttr().Get(), mesh.GetFaceVertexCountsAttr().Get(),
                             mesh.GetFaceVertexIndicesAttr().Get())
    if points is None or counts is None or index is None or len(points) == 0 or len(counts) == 0:
        warnings.warn(f"USD mesh {prim.GetPath()} has no points or faces: skipped")
        return
    points = _finite(prim, "points", points)
    counts, index = np.asarray(counts, np.int64), np.asarray(index, np.int64)
    holes = np.asarray(mesh.GetHoleIndicesAttr().Get() or [], np.int64)
    if (counts.sum() != len(index) or np.any(counts < 3) or index.min() < 0 or index.max() >= len(points)
            or np.any((holes < 0) | (holes >= len(counts)))):
        raise ValueError(f"USD mesh {prim.GetPath()}: malformed faceVertexCounts / faceVertexIndices / holeIndices")
    keep = np.ones(len(counts), bool)
    keep[holes] = False
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tri = []
    for face in np.flatnonzero(keep):
        corners = index[starts[face]: starts[face] + counts[face]]
        tri += [corners[list(t)] for t in _polygon_triangles(points[corners])]
    if tri:
        parts.mesh(_apply(points[np.array(tri)], m), _colour(prim))


def _cube(prim, m, parts, cfg):
    from pxr import UsdGeom

    size = float(_finite(prim, "size", UsdGeom.Cube(prim).GetSizeAttr().Get()))
    up = _upright(m)
    if up is None:
        parts.mesh(_apply(_box_triangles(np.full(3, size / 2)), m), _colour(prim))
        return
    v, a, scale = up
    h = [k for k in range(3) if k != v]
    half = np.array([scale[h[0]], scale[h[1]], scale[v]]) * size / 2
    parts.box(m[3, :3], half, np.arctan2(a[h[0], 1], a[h[0], 0]), _colour(prim))


def _cylinder(prim, m, parts, cfg):
    from pxr import UsdGeom

    cyl = UsdGeom.Cylinder(prim)
    r, height = (float(_finite(prim, n, x)) for n, x in (("radius", cyl.GetRadiusAttr().Get()),
                                                         ("height", cyl.GetHeightAttr().Get())))
    axis = _AXES[str(cyl.GetAxisAttr().Get())]
    k, up = axis.index(2), _upright(m)
    if up is not None and up[0] == k:
        s = up[2][[i for i in range(3) if i != k]]
        if abs(s[0] - s[1]) <= 1e-6 * s.max():
            parts.cylinder(m[3, :3], r * s[0], height / 2 * up[2][k], _colour(prim))
            return
    tri = _revolve(r, height / 2, False, cfg.segments)
    parts.mesh(_apply(tri[..., axis], m), _colour(prim))


def _sphere(prim, m, parts, cfg):
    from pxr import UsdGeom

    r = float(_finite(prim, "radius", UsdGeom.Sphere(prim).GetRadiusAttr().Get()))
    parts.mesh(_apply(_revolve(r, 0.0, True, cfg.segments), m), _colour(prim))


def _capsule(prim, m, parts, cfg):
    from pxr import UsdGeom

    cap = UsdGeom.Capsule(prim)
    r, height = (float(_finite(prim, n, x)) for n, x in (("radius", cap.GetRadiusAttr().Get()),
                                                         ("height", cap.GetHeightAttr().Get())))
    tri = _revolve(r, height / 2, True, cfg.segments)
    parts.mesh(_apply(tri[..., _AXES[str(cap.GetAxisAttr().Get())]], m), _colour(prim))


_HANDLERS = {"Mesh": _mesh, "Cube": _cube, "Cylinder": _cylinder, "Sphere": _sphere, "Capsule": _capsule}


def _box_triangles(half) -> np.ndarray:
    c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64) * half
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return np.array([[c[q[0]], c[q[k]], c[q[k + 1]]] for q in quads for k in (1, 2)])


def _revolve(radius, half, rounded: bool, n: int) -> np.ndarray:
    """Triangles of a z-axis solid: a cylinder (radius, half length ``half``) with flat or hemispherical
    ends; ``rounded`` with ``half = 0`` is a sphere."""
    if rounded:
        a = np.linspace(0, np.pi / 2, max(2, n // 4) + 1)
        prof = [(radius * np.sin(t), -half - radius * np.cos(t)) for t in a]
        prof += [(radius * np.cos(t), half + radius * np.sin(t)) for t in a]
    else:
        prof = [(0.0, -half), (radius, -half), (radius, half), (0.0, half)]
    rad, z = np.array(prof).T
    phi = np.linspace(0, 2 * np.pi, n + 1)
    ring = np.stack([rad[:, None] * np.cos(phi), rad[:, None] * np.sin(phi), np.repeat(z[:, None], n + 1, 1)], -1)
    a, b, c, d = ring[:-1, :-1], ring[:-1, 1:], ring[1:, 1:], ring[1:, :-1]
    tri = np.concatenate([np.stack([a, b, c], -2), np.stack([a, c, d], -2)]).reshape(-1, 3, 3)
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    return tri[area > 1e-12 * max(radius, half) ** 2]


class _Walk:
    """Draws the visible geometry under a prim into ``parts``; ``post`` maps a prim's world transform to
    the one it is drawn with (the identity, or an instance of a PointInstancer's prototype)."""

    def __init__(self, stage, frame, parts, cfg):
        from pxr import Usd, UsdGeom

        self.stage, self.frame, self.parts, self.cfg = stage, frame, parts, cfg
        self.cache = UsdGeom.XformCache(Usd.TimeCode.Default())

    def world(self, prim) -> np.ndarray:
        return _finite(prim, "transform", self.cache.GetLocalToWorldTransform(prim))

    def draw(self, root, post: np.ndarray) -> None:
        from pxr import Usd, UsdGeom

        skip = {UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy}
        it = iter(Usd.PrimRange(root, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)))
        for prim in it:
            if not prim.IsA(UsdGeom.Imageable):
                continue
            img = UsdGeom.Imageable(prim)
            if img.ComputeVisibility() == UsdGeom.Tokens.invisible or img.ComputePurpose() in skip:
                it.PruneChildren()
                continue
            if prim.IsA(UsdGeom.PointInstancer):
                self.instances(prim, post)
                it.PruneChildren()  # prototypes are drawn only where instanced
                continue
            if not prim.IsA(UsdGeom.Gprim):
                continue
            handler = _HANDLERS.get(str(prim.GetTypeName()))
            if handler is None:
                warnings.warn(f"USD prim {prim.GetPath()} of type {prim.GetTypeName()} is not supported: skipped")
                continue
            handler(prim, self.world(prim) @ post @ self.frame, self.parts, self.cfg)

    def instances(self, prim, post: np.ndarray) -> None:
        """Each instance of a PointInstancer: its prototype's subtree, moved by the instance transform."""
        from pxr import Usd, UsdGeom

        inst, t = UsdGeom.PointInstancer(prim), Usd.TimeCode.Default()
        protos = [self.stage.GetPrimAtPath(p) for p in inst.GetPrototypesRel().GetForwardedTargets()]
        ids = np.asarray(inst.GetProtoIndicesAttr().Get(t) or [], np.int64)
        xforms = np.asarray(inst.ComputeInstanceTransformsAtTime(
            t, t, UsdGeom.PointInstancer.IncludeProtoXform, UsdGeom.PointInstancer.IgnoreMask), np.float64)
        xforms = xforms.reshape(-1, 4, 4)
        if len(xforms) != len(ids) or np.any((ids < 0) | (ids >= len(protos))) or not all(protos):
            raise ValueError(f"USD PointInstancer {prim.GetPath()}: malformed prototypes, protoIndices or "
                             f"instance attributes")
        mask = np.asarray(inst.ComputeMaskAtTime(t) or np.ones(len(ids), bool), bool)
        outer = self.world(prim) @ post
        for k in np.flatnonzero(mask):
            root = protos[ids[k]]  # instance transforms include the prototype root's own transform
            self.draw(root, np.linalg.inv(self.world(root)) @ _finite(prim, "instance transform", xforms[k]) @ outer)


def _check_dependencies(path) -> None:
    from pxr import UsdUtils

    _, _, unresolved = UsdUtils.ComputeAllDependencies(str(path))
    if unresolved:
        raise ValueError(f"USD stage {path}: cannot resolve {', '.join(map(str, unresolved))}")


def load_usd(path, cfg: ImportConfig = ImportConfig(), meters_per_unit: float | None = None,
             up: str | None = None) -> Scene:
    """The stage at ``path`` as a scene (module doc): primitives, triangles and collision boxes."""
    stage = _open(path)
    _check_dependencies(path)
    parts = Parts()
    _Walk(stage, _stage_frame(stage, meters_per_unit, up), parts, cfg).draw(stage.GetPseudoRoot(), np.eye(4))
    try:
        return assemble(parts, cfg)
    except ValueError as e:
        raise ValueError(f"USD stage {path}: {e}") from None
