"""Ray-casting stage, numpy reference (float64): front-to-back compositing of a region volume.

What ``kernels/raycast.cl`` computes, without its empty-space skipping (which must not change
the image): trilinear, opacity-weighted samples along each camera ray (world frame, region
voxel units), composited over the premultiplied background.
"""

from __future__ import annotations

import numpy as np

from ..core.camera import Camera
from .settings import RenderSettings


def premultiplied_background(settings: RenderSettings) -> np.ndarray:
    """The settings' linear background as premultiplied RGBA (4,), float64."""
    bg = np.asarray(settings.background, dtype=np.float64)
    return np.concatenate([bg[:3] * bg[3], bg[3:]])


def raycast_reference(volume: np.ndarray, origin: np.ndarray, h: float, camera: Camera,
                      settings: RenderSettings) -> np.ndarray:
    """Image (H, W, 4) float64 ray-cast from a region volume (nz, ny, nx, 4): the kernel's reference.

    ``volume``: premultiplied RGBA already corrected for the step, as
    :func:`evaluate_reference` and :meth:`Renderer.volume` give it. No empty-space
    skipping (the kernel's skipping must not change anything).
    """
    vol = np.asarray(volume, dtype=np.float64)
    nz, ny, nx = vol.shape[:3]
    n = np.array([nx, ny, nz], dtype=np.float64)
    padded = np.pad(vol, ((1, 2), (1, 2), (1, 2), (0, 0)))
    o, d = camera.rays()
    o = ((o - np.asarray(origin)) / h).reshape(-1, 3)
    d = d.reshape(-1, 3)
    dsafe = np.where(np.abs(d) > 1e-30, d, 1e-30)
    inv = 1.0 / dsafe
    ta, tb = (-0.5 - o) * inv, (n + 0.5 - o) * inv
    t_near = np.maximum(np.minimum(ta, tb).max(axis=1), 0.0)
    t_far = np.maximum(ta, tb).min(axis=1)
    step = settings.step
    acc = np.zeros((len(o), 4))
    live = t_far > t_near
    k = 0
    while live.any():
        t = t_near + (k + 0.5) * step
        live &= t <= t_far
        idx = np.flatnonzero(live)
        if not len(idx):
            break
        p = o[idx] + t[idx, None] * d[idx]
        q = p - 0.5 + 1.0  # +1: the padding
        i0 = np.floor(q).astype(np.int64)
        f = q - i0
        i0 = np.clip(i0, 0, np.array([nx, ny, nz]) + 1)
        s = np.zeros((len(idx), 4))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                         * (f[:, 2] if dz else 1 - f[:, 2]))
                    s += w[:, None] * padded[i0[:, 2] + dz, i0[:, 1] + dy, i0[:, 0] + dx]
        acc[idx] += (1.0 - acc[idx, 3:4]) * s
        live[idx[acc[idx, 3] > settings.alpha_stop]] = False
        k += 1
    bg = premultiplied_background(settings)
    img = acc + (1.0 - acc[:, 3:4]) * bg
    return img.reshape(camera.height, camera.width, 4)
