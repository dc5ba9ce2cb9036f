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
