"""A numpy ray caster for the ground plane and yaw-rotated boxes.

Written by hand because no maintained PyPI renderer does headless, CPU-only, exactly
reproducible ray casting of a few hundred boxes with per-pixel object ids and labels at the
speed we need; the whole renderer is a few array passes. Each box is tested only against the
rays inside its projected screen rectangle (clipped at the near plane), so the cost follows the
screen area the boxes cover rather than boxes x pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avo_xai.data.synthetic.scene import Boxes

NEAR = 0.1
_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
_EDGES = np.array([[a, b] for a in range(8) for b in range(a + 1, 8)
                   if np.sum(np.abs(_CORNERS[a] - _CORNERS[b])) == 2])


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of a pinhole camera; pixel (u, v) has its centre at image coordinate (u, v)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def rays(self) -> np.ndarray:
        """Ray directions in the camera frame with z = 1, row-major over pixels: (H*W, 3)."""
        v, u = np.mgrid[0:self.height, 0:self.width]
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u, float)], -1)
        return d.reshape(-1, 3)


@dataclass
class Hits:
    """Per-ray nearest intersection; ``t`` is the camera depth (ray directions have z = 1)."""

    t: np.ndarray  # (N,) inf where the ray hits nothing
    kind: np.ndarray  # (N,) 0 sky, 1 ground, 2 box
    box: np.ndarray  # (N,) index into the boxes, -1 elsewhere
    face: np.ndarray  # (N,) 2*axis + (ray runs along +axis), -1 elsewhere


def _yaw_rotate_to_local(vec: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    x, y, z = vec[..., 0], vec[..., 1], vec[..., 2]
    return np.stack([cos * x - sin * z, y, sin * x + cos * z], axis=-1)


def box_corners(boxes: Boxes) -> np.ndarray:
    """(M, 8, 3) corners in the map frame."""
    local = _CORNERS[None] * boxes.half[:, None, :]
    c, s = np.cos(boxes.yaw)[:, None], np.sin(boxes.yaw)[:, None]
    x, y, z = local[..., 0], local[..., 1], local[..., 2]
    world = np.stack([c * x + s * z, y, -s * x + c * z], axis=-1)
    return world + boxes.center[:, None, :]


def screen_rects(boxes: Boxes, cam_to_map: np.ndarray, cam: PinholeCamera, far: float):
    """Pixel rectangles [u0, u1) x [v0, v1) that bound each box's projection (empty if unseen)."""
    R, o = cam_to_map[:3, :3], cam_to_map[:3, 3]
    pc = (box_corners(boxes) - o) @ R  # (M, 8, 3) camera frame
    z = pc[..., 2]
    front = z > NEAR
    a, b = pc[:, _EDGES[:, 0]], pc[:, _EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    cross = (za - NEAR) * (zb - NEAR) < 0
    w = np.where(cross, (NEAR - za) / np.where(cross, zb - za, 1.0), 0.0)
    clip = a + (b - a) * w[..., None]
    pts = np.concatenate([pc, clip], axis=1)
    ok = np.concatenate([front, cross], axis=1)
    zz = np.where(ok, pts[..., 2], 1.0)
    u = cam.fx * pts[..., 0] / zz + cam.cx
    v = cam.fy * pts[..., 1] / zz + cam.cy
    inf = np.inf
    u0 = np.floor(np.where(ok, u, inf).min(1)) - 1
    u1 = np.ceil(np.where(ok, u, -inf).max(1)) + 2
    v0 = np.floor(np.where(ok, v, inf).min(1)) - 1
    v1 = np.ceil(np.where(ok, v, -inf).max(1)) + 2
    visible = ok.any(1) & (np.where(front, z, inf).min(1) < far)
    u0 = np.clip(np.nan_to_num(u0, posinf=cam.width), 0, cam.width).astype(np.int64)
    u1 = np.clip(np.nan_to_num(u1, neginf=0), 0, cam.width).astype(np.int64)
    v0 = np.clip(np.nan_to_num(v0, posinf=cam.height), 0, cam.height).astype(np.int64)
    v1 = np.clip(np.nan_to_num(v1, neginf=0), 0, cam.height).astype(np.int64)
    visible &= (u1 > u0) & (v1 > v0)
    return u0, u1, v0, v1, visible


def cast(cam_to_map: np.ndarray, cam: PinholeCamera, rays_cam: np.ndarray, boxes: Boxes,
         far: float, only: np.ndarray | None = None) -> Hits:
    """Nearest hit of every pixel ray against the ground plane Y = 0 and the boxes; with
    ``only`` (a bool per ray) the boxes are tested against those rays alone (the hits of the
    others are then the ground's or the sky's, not to be used)."""
    R, o = cam_to_map[:3, :3], cam_to_map[:3, 3]
    d = rays_cam @ R.T  # (N, 3) map frame, camera depth = t
    n = len(d)
    t_best = np.full(n, np.inf)
    kind = np.zeros(n, np.int8)
    down = d[:, 1] > 1e-9
    tg = np.where(down, -o[1] / np.where(down, d[:, 1], 1.0), np.inf)
    tg[tg > far] = np.inf
    ground = np.isfinite(tg)
    t_best[ground] = tg[ground]
    kind[ground] = 1
    box_idx = np.full(n, -1, np.int64)
    face = np.full(n, -1, np.int8)
    if len(boxes):
        u0, u1, v0, v1, visible = screen_rects(boxes, cam_to_map, cam, far)
        ids = np.flatnonzero(visible)
        if len(ids):
            w, h = u1[ids] - u0[ids], v1[ids] - v0[ids]
            counts = w * h
            pair_box = np.repeat(ids, counts)
            start = np.repeat(np.cumsum(counts) - counts, counts)
            k = np.arange(counts.sum()) - start
            wb = np.repeat(w, counts)
            ray = (np.repeat(v0[ids], counts) + k // wb) * cam.width + np.repeat(u0[ids], counts) + k % wb
            if only is not None:
                keep = only[ray]
                ray, pair_box = ray[keep], pair_box[keep]
            t_near, axis, positive, ok = _slab_test(o, d, boxes, ray, pair_box)
            ray, pair_box, t_near, axis, positive = ray[ok], pair_box[ok], t_near[ok], axis[ok], positive[ok]
            ok = (t_near > NEAR) & (t_near < far)
            ray, pair_box, t_near, axis, positive = ray[ok], pair_box[ok], t_near[ok], axis[ok], positive[ok]
            # z-buffer: the nearest pair per ray; exact ties (coplanar faces of touching
            # buildings) go to the higher box index so that the result never depends on order
            t_box = np.full(n, np.inf)
            np.minimum.at(t_box, ray, t_near)
            win = np.flatnonzero(t_near == t_box[ray])
            best = np.full(n, -1, np.int64)
            np.maximum.at(best, ray[win], win)
            r = np.flatnonzero(best >= 0)
            w = best[r]
            closer = t_box[r] < t_best[r]
            r, w = r[closer], w[closer]
            t_best[r] = t_near[w]
            kind[r] = 2
            box_idx[r] = pair_box[w]
            face[r] = (2 * axis[w] + positive[w]).astype(np.int8)
    return Hits(t=t_best, kind=kind, box=box_idx, face=face)


def _slab_test(o: np.ndarray, d: np.ndarray, boxes: Boxes, ray: np.ndarray, pair_box: np.ndarray):
    """Ray/box intersection for (ray, box) pairs in the box frame (float32: it is the hot loop).

    Returns the entry distance, the axis of the entry face, whether the ray runs along +axis
    there, and whether the ray hits at all.
    """
    c = np.cos(boxes.yaw).astype(np.float32)
    s = np.sin(boxes.yaw).astype(np.float32)
    rel = (o[None] - boxes.center).astype(np.float32)
    ox = (c * rel[:, 0] - s * rel[:, 2])[pair_box]
    oy = rel[:, 1][pair_box]
    oz = (s * rel[:, 0] + c * rel[:, 2])[pair_box]
    d32 = d.astype(np.float32)
    dxw, dy, dzw = d32[ray, 0], d32[ray, 1], d32[ray, 2]
    cb, sb = c[pair_box], s[pair_box]
    dx = cb * dxw - sb * dzw
    dz = sb * dxw + cb * dzw
    half = boxes.half.astype(np.float32)[pair_box]
    t_near = np.full(len(ray), -np.inf, np.float32)
    t_far = np.full(len(ray), np.inf, np.float32)
    axis = np.zeros(len(ray), np.int8)
    positive = np.zeros(len(ray), bool)
    for k, (ok_, dk) in enumerate(((ox, dx), (oy, dy), (oz, dz))):
        dk = np.where(np.abs(dk) < 1e-9, np.float32(1e-9), dk)
        inv = np.float32(1.0) / dk
        h = half[:, k]
        t1 = (-h - ok_) * inv
        t2 = (h - ok_) * inv
        lo = np.minimum(t1, t2)
        hi = np.maximum(t1, t2)
        better = lo > t_near
        t_near = np.where(better, lo, t_near)
        axis[better] = k
        positive[better] = dk[better] > 0
        np.minimum(t_far, hi, out=t_far)
    return t_near.astype(np.float64), axis, positive, t_near <= t_far
