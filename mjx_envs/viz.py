"""Pictures: top-down scene maps with paths, camera frames, GIFs."""
from __future__ import annotations

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches  # noqa: E402
from PIL import Image  # noqa: E402


def _boxes(ax, scene):
    for i in np.flatnonzero(np.asarray(scene.box_valid)):
        (x, y, _), (hx, hy, _) = scene.box_pos[i], scene.box_half[i]
        yaw = float(scene.box_yaw[i])
        c, s = np.cos(yaw), np.sin(yaw)
        corner = (x - c * hx + s * hy, y - s * hx - c * hy)
        visible = bool(scene.box_visible[i])
        ax.add_patch(patches.Rectangle(
            corner, 2 * hx, 2 * hy, angle=np.degrees(yaw), facecolor=scene.box_rgb[i] if visible else "none",
            edgecolor="k" if visible else "0.5", hatch=None if visible else "//", lw=0.5))


def _cylinders(ax, scene):
    for i in np.flatnonzero(np.asarray(scene.cyl_valid)):
        x, y, _ = scene.cyl_pos[i]
        ax.add_patch(patches.Circle((x, y), float(scene.cyl_radius[i]), facecolor=scene.cyl_rgb[i],
                                    edgecolor="k", lw=0.5))


def _triangles(ax, scene):
    for i in np.flatnonzero(np.asarray(scene.tri_valid)):
        ax.add_patch(patches.Polygon(np.asarray(scene.tri[i])[:, :2], facecolor=scene.tri_rgb[i], alpha=0.3, lw=0))


def top_down(path_png, scene, path=None, start=None, goal=None, success_radius=1.5, title=None):
    """Obstacles (collision-only boxes hatched), the driven ``path`` (T, 2), start and goal."""
    scene = jax.tree.map(np.asarray, scene)
    fig, ax = plt.subplots(figsize=(7, 7))
    _triangles(ax, scene)
    _boxes(ax, scene)
    _cylinders(ax, scene)
    if path is not None:
        ax.plot(path[:, 0], path[:, 1], "b-", lw=1.5, label="path")
    if start is not None:
        ax.plot(start[0], start[1], "go", ms=8, label="start")
        ax.arrow(start[0], start[1], 0.6 * np.cos(start[2]), 0.6 * np.sin(start[2]), color="g", width=0.05)
    if goal is not None:
        ax.plot(goal[0], goal[1], "r*", ms=14, label="goal")
        ax.add_patch(patches.Circle(goal[:2], success_radius, fill=False, ec="r", ls="--"))
    xmin, xmax, ymin, ymax = scene.bounds
    ax.set_xlim(xmin - 0.5, xmax + 0.5)
    ax.set_ylim(ymin - 0.5, ymax + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.savefig(path_png, dpi=120, bbox_inches="tight")
    plt.close(fig)


def to_uint8(rgb) -> np.ndarray:
    return (np.clip(np.asarray(rgb), 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def depth_image(depth, max_depth=None) -> np.ndarray:
    """Depth (H, W) as a grey uint8 image: near bright, far dark, no hit black."""
    d = np.asarray(depth, np.float64)
    hit = np.isfinite(d) & (d > 0)
    top = max_depth or (d[hit].max() if hit.any() else 1.0)
    img = np.where(hit, 255 * (1 - np.clip(d / top, 0, 1)) * 0.85 + 38, 0)
    return np.repeat(img.astype(np.uint8)[..., None], 3, -1)


def frame_png(path_png, rgb_u8, depth):
    """RGB and depth side by side."""
    Image.fromarray(np.concatenate([rgb_u8, depth_image(depth)], 1)).save(path_png)


def gif(path_gif, frames, fps: float = 10.0):
    """Animated GIF of uint8 frames (T, H, W, 3)."""
    imgs = [Image.fromarray(f) for f in frames]
    imgs[0].save(path_gif, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
