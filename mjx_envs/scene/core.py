"""The scene representation shared by the ray caster, the MJCF writer and the planners.

A scene is a fixed-size, padded set of primitives so that different scenes stack into one
vmapped batch. The floor is the plane z = 0. Padding entries have ``*_valid = False``.
Boxes may be collision-only (``box_visible = False``: they approximate a mesh for physics
and are invisible to the camera); triangles are visual only (ray-cast exactly, never
collided with directly). Units are metres, z up.
"""
from __future__ import annotations

import numpy as np
from flax import struct
import jax.numpy as jnp


@struct.dataclass
class Scene:
    box_pos: jnp.ndarray  # [NB, 3] centre
    box_half: jnp.ndarray  # [NB, 3] half extents in the box frame
    box_yaw: jnp.ndarray  # [NB] rotation about z, radians
    box_rgb: jnp.ndarray  # [NB, 3] colour in [0, 1]
    box_valid: jnp.ndarray  # [NB] bool
    box_visible: jnp.ndarray  # [NB] bool: False for collision-only boxes
    cyl_pos: jnp.ndarray  # [NC, 3] centre (upright cylinders, axis z)
    cyl_radius: jnp.ndarray  # [NC]
    cyl_half_height: jnp.ndarray  # [NC]
    cyl_rgb: jnp.ndarray  # [NC, 3]
    cyl_valid: jnp.ndarray  # [NC] bool
    tri: jnp.ndarray  # [NT, 3, 3] vertices
    tri_rgb: jnp.ndarray  # [NT, 3]
    tri_valid: jnp.ndarray  # [NT] bool
    bounds: jnp.ndarray  # [4] xmin, xmax, ymin, ymax of the navigable area
    floor_rgb: jnp.ndarray  # [2, 3] checker colours of the floor

    @property
    def sizes(self) -> tuple[int, int, int]:
        return self.box_valid.shape[-1], self.cyl_valid.shape[-1], self.tri_valid.shape[-1]


def empty_scene(nb: int, nc: int, nt: int, bounds=(-10.0, 10.0, -10.0, 10.0)) -> Scene:
    """A scene with room for ``nb`` boxes, ``nc`` cylinders and ``nt`` triangles, all invalid."""
    f = np.float32
    return Scene(
        box_pos=np.zeros((nb, 3), f), box_half=np.full((nb, 3), 0.5, f), box_yaw=np.zeros(nb, f),
        box_rgb=np.full((nb, 3), 0.5, f), box_valid=np.zeros(nb, bool), box_visible=np.ones(nb, bool),
        cyl_pos=np.zeros((nc, 3), f), cyl_radius=np.full(nc, 0.5, f), cyl_half_height=np.full(nc, 0.5, f),
        cyl_rgb=np.full((nc, 3), 0.5, f), cyl_valid=np.zeros(nc, bool),
        tri=np.zeros((nt, 3, 3), f), tri_rgb=np.full((nt, 3), 0.5, f), tri_valid=np.zeros(nt, bool),
        bounds=np.asarray(bounds, f), floor_rgb=np.asarray([[0.55, 0.5, 0.45], [0.4, 0.37, 0.33]], f),
    )


class Parts:
    """Primitives collected in NumPy lists, assembled into a padded ``Scene`` by ``scene``."""

    def __init__(self):
        self.boxes, self.cylinders, self.triangles = [], [], []

    def box(self, pos, half, yaw=0.0, rgb=(0.5, 0.5, 0.5), visible=True):
        self.boxes.append((np.asarray(pos, float), np.asarray(half, float), float(yaw), np.asarray(rgb, float),
                           bool(visible)))

    def cylinder(self, pos, radius, half_height, rgb=(0.5, 0.5, 0.5)):
        self.cylinders.append((np.asarray(pos, float), float(radius), float(half_height), np.asarray(rgb, float)))

    def mesh(self, tri, rgb=(0.5, 0.5, 0.5)):
        tri = np.asarray(tri, float).reshape(-1, 3, 3)
        self.triangles.append((tri, np.broadcast_to(np.asarray(rgb, float), (len(tri), 3))))

    @property
    def counts(self) -> tuple[int, int, int]:
        return len(self.boxes), len(self.cylinders), sum(len(t) for t, _ in self.triangles)

    def scene(self, bounds, sizes=None, floor_rgb=None) -> Scene:
        """The scene padded to ``sizes`` = (boxes, cylinders, triangles) (default: exact counts)."""
        counts = self.counts
        sizes = counts if sizes is None else tuple(sizes)
        if any(c > s for c, s in zip(counts, sizes)):
            raise ValueError(f"scene has (boxes, cylinders, triangles) = {counts}, more than the padded sizes {sizes}")
        s = empty_scene(*sizes, bounds=bounds)
        f = np.float32
        fill = lambda a, rows: a if not rows else np.concatenate([np.asarray(rows, a.dtype), a[len(rows):]])
        b = self.boxes
        s = s.replace(
            box_pos=fill(s.box_pos, [x[0] for x in b]), box_half=fill(s.box_half, [x[1] for x in b]),
            box_yaw=fill(s.box_yaw, [x[2] for x in b]), box_rgb=fill(s.box_rgb, [x[3] for x in b]),
            box_valid=fill(s.box_valid, [True] * len(b)), box_visible=fill(s.box_visible, [x[4] for x in b]))
        c = self.cylinders
        s = s.replace(
            cyl_pos=fill(s.cyl_pos, [x[0] for x in c]), cyl_radius=fill(s.cyl_radius, [x[1] for x in c]),
            cyl_half_height=fill(s.cyl_half_height, [x[2] for x in c]), cyl_rgb=fill(s.cyl_rgb, [x[3] for x in c]),
            cyl_valid=fill(s.cyl_valid, [True] * len(c)))
        if self.triangles:
            tri = np.concatenate([t for t, _ in self.triangles]).astype(f)
            rgb = np.concatenate([r for _, r in self.triangles]).astype(f)
            s = s.replace(tri=fill(s.tri, list(tri)), tri_rgb=fill(s.tri_rgb, list(rgb)),
                          tri_valid=fill(s.tri_valid, [True] * len(tri)))
        if floor_rgb is not None:
            s = s.replace(floor_rgb=np.asarray(floor_rgb, f))
        return s


def pad_scene(scene: Scene, sizes) -> Scene:
    """``scene`` (NumPy leaves, unbatched) with room for ``sizes`` = (boxes, cylinders, triangles)."""
    have = scene.sizes
    if any(h > s for h, s in zip(have, sizes)):
        raise ValueError(f"cannot pad a scene of sizes {have} down to {sizes}")
    blank = empty_scene(*sizes)
    out = {}
    for name in Scene.__dataclass_fields__:
        a, b = np.asarray(getattr(scene, name)), np.asarray(getattr(blank, name))
        out[name] = a if a.shape == b.shape or name in ("bounds", "floor_rgb") else np.concatenate([a, b[len(a):]])
    return Scene(**out)


def stack_scenes(scenes) -> Scene:
    """Scenes of equal padded sizes stacked along a new leading axis (NumPy leaves)."""
    scenes = list(scenes)
    sizes = {s.sizes for s in scenes}
    if len(sizes) != 1:
        raise ValueError(f"scenes have different padded sizes {sorted(sizes)}: pad them to one size (pad_scene)")
    return Scene(**{n: np.stack([np.asarray(getattr(s, n)) for s in scenes]) for n in Scene.__dataclass_fields__})
