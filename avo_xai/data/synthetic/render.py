"""Shading: turns ray hits into an RGB image, Cityscapes labels, a moving-object mask and depth.

Thin painted features (lane markings, window edges, tile joints) are drawn with analytic pixel
coverage from the surface footprint of each pixel, and textures are mip-mapped, so that distant
surfaces neither alias nor flicker as the camera moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avo_xai.data.synthetic import scene as S
from avo_xai.data.synthetic.city import LANE_WIDTH, City
from avo_xai.data.synthetic.raycast import Hits, PinholeCamera, _yaw_rotate_to_local
from avo_xai.data.synthetic.scene import Boxes
from avo_xai.data.synthetic.textures import MipTexture, hash01


@dataclass
class Lighting:
    sun: np.ndarray  # unit vector towards the sun, map frame
    ambient: float
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray
    haze_distance: float


@dataclass
class RenderedFrame:
    rgb: np.ndarray  # (H, W, 3) uint8
    semantic: np.ndarray  # (H, W) uint8 Cityscapes label ids
    dynamic: np.ndarray  # (H, W) uint8, 255 on moving objects
    depth: np.ndarray  # (H, W) float32 camera depth in metres, inf on sky
    object_id: np.ndarray  # (H, W) int32, 0 on ground and sky
    points: np.ndarray  # (H, W, 3) float64 map-frame hit points (NaN on sky)


def _coverage(distance: np.ndarray, half_width: float, footprint: np.ndarray) -> np.ndarray:
    """Fraction of a pixel covered by a stripe of the given half width (analytic box filter)."""
    return np.clip((half_width - np.abs(distance)) / footprint + 0.5, 0.0, 1.0)


def _dashed(along: np.ndarray, period: float, on: float, footprint: np.ndarray) -> np.ndarray:
    phase = np.mod(along, period)
    return _coverage(phase - on / 2.0, on / 2.0, footprint)


def _mix(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    return a + (b - a) * w[:, None]


class Shader:
    """Colours hits of one frame; holds the city, textures and lighting of a sequence."""

    def __init__(self, city: City, textures: dict[str, MipTexture], lighting: Lighting, cam: PinholeCamera):
        self.city = city
        self.tex = textures
        self.light = lighting
        self.cam = cam

    # -- ground --------------------------------------------------------------------------------
    def ground(self, p: np.ndarray, fp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.city
        X, Z = p[:, 0], p[:, 2]
        ix = _nearest_index(c.xs, X)
        iz = _nearest_index(c.zs, Z)
        lx = X - c.xs[ix]
        lz = Z - c.zs[iz]
        on_v = np.abs(lx) < c.half_road_x[ix]
        on_h = np.abs(lz) < c.half_road_z[iz]
        walk = (np.abs(lx) < c.half_width_x[ix]) | (np.abs(lz) < c.half_width_z[iz])
        road = on_v | on_h
        label = np.where(road, S.ROAD, np.where(walk, S.SIDEWALK, S.TERRAIN)).astype(np.uint8)
        n = len(X)
        rgb = np.empty((n, 3), np.float32)
        # asphalt
        r = road
        if r.any():
            tex = self.tex["asphalt"].sample(X[r], Z[r], fp[r])
            base = (0.30 + 0.07 * tex)[:, None] * np.array([1.0, 1.0, 1.04], np.float32)
            paint = self._markings(lx[r], lz[r], ix[r], iz[r], on_v[r], on_h[r], fp[r])
            rgb[r] = _mix(base, np.array([0.86, 0.86, 0.82], np.float32) * (0.95 + 0.05 * tex[:, None]), paint)
        w = ~road & walk
        if w.any():
            tex = self.tex["concrete"].sample(X[w], Z[w], fp[w])
            jx = _coverage(np.mod(X[w] + 0.3, 0.6) - 0.3, 0.015, fp[w])
            jz = _coverage(np.mod(Z[w] + 0.3, 0.6) - 0.3, 0.015, fp[w])
            joints = np.maximum(jx, jz)
            base = (0.56 + 0.06 * tex)[:, None] * np.array([1.0, 0.98, 0.95], np.float32)
            rgb[w] = base * (1.0 - 0.35 * joints)[:, None]
        g = ~road & ~walk
        if g.any():
            tex = self.tex["grass"].sample(X[g], Z[g], fp[g])
            rgb[g] = np.array([0.30, 0.40, 0.18], np.float32) * (0.8 + 0.2 * tex)[:, None]
        return rgb, label

    def _markings(self, lx, lz, ix, iz, on_v, on_h, fp) -> np.ndarray:
        """Paint coverage of lane lines, edge lines and zebra crossings."""
        c = self.city
        paint = np.zeros(len(lx), np.float32)
        for lat, along, lanes, half_road, cross_half, mine, other in (
            (lx, lz, c.lanes_x[ix], c.half_road_x[ix], c.half_width_z[iz], on_v, on_h),
            (lz, lx, c.lanes_z[iz], c.half_road_z[iz], c.half_width_x[ix], on_h, on_v),
        ):
            straight = mine & ~other
            centre_single = _coverage(lat, 0.07, fp) * _dashed(along, 6.0, 3.0, fp)
            centre_double = np.maximum(_coverage(np.abs(lat) - 0.16, 0.06, fp), 0)
            centre = np.where(lanes >= 2, centre_double, centre_single)
            divider = _coverage(np.abs(lat) - LANE_WIDTH, 0.06, fp) * _dashed(along, 9.0, 3.0, fp) * (lanes >= 2)
            edge = _coverage(np.abs(lat) - lanes * LANE_WIDTH, 0.07, fp) * (half_road > lanes * LANE_WIDTH + 0.5)
            lines = np.maximum(np.maximum(centre, divider), edge)
            # zebra crossing just before the cross street's sidewalk edge, across the driving lanes
            dist = np.abs(along) - cross_half
            zebra_zone = (dist > 0.5) & (dist < 4.0) & (np.abs(lat) < lanes * LANE_WIDTH)
            zebra = _coverage(np.mod(lat + 0.25, 1.0) - 0.5, 0.25, fp) * zebra_zone
            # the stop line of the lanes that approach the crossing
            stop = _coverage(dist - 4.6, 0.2, fp) * (np.abs(lat) < lanes * LANE_WIDTH) * (lat * np.sign(along) > 0)
            dashes_ok = np.abs(along) - cross_half > 5.0
            lines = lines * dashes_ok
            paint = np.where(straight, np.maximum(paint, np.maximum(lines, np.maximum(zebra, stop))), paint)
        return paint

    # -- boxes ---------------------------------------------------------------------------------
    def boxes(self, boxes: Boxes, idx: np.ndarray, face: np.ndarray, p: np.ndarray, fp: np.ndarray):
        """Colour and normal of box hits (``idx`` into ``boxes``)."""
        c, s = np.cos(boxes.yaw[idx]), np.sin(boxes.yaw[idx])
        pl = _yaw_rotate_to_local(p - boxes.center[idx], c, s)
        half = boxes.half[idx]
        axis = face // 2
        entering_positive = face % 2 == 1  # ray runs along +axis: it hit the negative face
        height = half[:, 1] - pl[:, 1]  # above the box bottom
        u = np.where(axis == 0, pl[:, 2], pl[:, 0])
        v = np.where(axis == 1, pl[:, 2], height)
        normal_local = np.zeros_like(pl)
        normal_local[np.arange(len(idx)), axis] = np.where(entering_positive, -1.0, 1.0)
        nx, nz = normal_local[:, 0], normal_local[:, 2]
        normal = np.stack([c * nx + s * nz, normal_local[:, 1], -s * nx + c * nz], -1)
        mat = boxes.material[idx]
        colour = boxes.color[idx].astype(np.float32)
        param = boxes.param[idx]
        obj = boxes.obj[idx]
        out = np.empty((len(idx), 3), np.float32)
        side = axis != 1
        front = (axis == 2) & ~entering_positive  # the +z face: a vehicle's front
        for m in np.unique(mat):
            k = mat == m
            out[k] = self._box_material(int(m), colour[k], param[k], obj[k], u[k], v[k], fp[k],
                                        axis[k], side[k], front[k], half[k], pl[k])
        return out, normal

    def _box_material(self, m, colour, param, obj, u, v, fp, axis, side, front, half, pl):
        tex = self.tex
        if m == S.FACADE:
            floor_h, spacing, win_w, phase = param.T
            plaster = tex["plaster"].sample(u + phase * 7, v + phase * 3, fp)
            base = colour * (0.82 + 0.12 * plaster)[:, None]
            uu = u + phase
            cell_u = np.mod(uu, spacing) - spacing / 2.0
            floor = np.floor(v / floor_h)
            cell_v = np.mod(v, floor_h)
            col = np.floor(uu / spacing)
            ground_floor = floor < 1
            win_h = np.where(ground_floor, floor_h * 0.62, 1.45)
            v_mid = np.where(ground_floor, 0.35 * floor_h + 0.2, floor_h * 0.52)
            ww = np.where(ground_floor, spacing * 0.4, win_w / 2.0)
            cover = _coverage(cell_u, ww, fp) * _coverage(cell_v - v_mid, win_h / 2.0, fp)
            cover *= side  # windows only on walls
            glass_l = 0.10 + 0.35 * hash01(obj, floor.astype(np.int64), col.astype(np.int64))
            glass = glass_l[:, None] * np.array([0.85, 0.95, 1.1], np.float32) + 0.05 * plaster[:, None]
            cornice = _coverage(cell_v - 0.06, 0.08, fp) * (floor >= 1)
            base = base * (1.0 - 0.35 * cornice)[:, None]
            plinth = _coverage(v - 0.3, 0.3, fp)
            base = base * (1.0 - 0.3 * plinth)[:, None]
            return _mix(base, glass, cover)
        if m in (S.CAR_BODY, S.BUS_BODY):
            phase, length = param[:, 0], param[:, 1]
            paint = tex["paint"].sample(u + phase, v + phase, fp)
            base = colour * (0.88 + 0.08 * paint)[:, None]
            bumper = _coverage(v - 0.15, 0.15, fp)
            base = _mix(base, np.full(3, 0.12, np.float32), bumper * 0.8)
            wheel_u = np.abs(u) - (length / 2.0 - 0.85)
            wheel = np.clip((0.34 - np.hypot(wheel_u, v - 0.34)) / fp + 0.5, 0, 1) * (axis == 0)
            base = _mix(base, np.full(3, 0.05, np.float32), wheel)
            if m == S.BUS_BODY:
                band = _coverage(v - 2.0, 0.6, fp) * (axis == 0) * _coverage(np.mod(u, 1.6) - 0.8, 0.72, fp)
                windscreen = _coverage(v - 1.9, 0.9, fp) * (axis == 2)
                glass = np.full(3, 0.12, np.float32) + 0.1 * paint[:, None]
                return _mix(base, glass, np.maximum(band, windscreen))
            ends = axis == 2
            lamp_u = np.abs(u) - 0.68
            lamp = _coverage(lamp_u, 0.16, fp) * _coverage(v - 0.7, 0.08, fp) * ends
            lamp_colour = np.where(front[:, None], np.array([0.95, 0.95, 0.85], np.float32),
                                   np.array([0.75, 0.05, 0.04], np.float32))
            base = _mix(base, lamp_colour, lamp)
            plate = _coverage(u, 0.26, fp) * _coverage(v - 0.4, 0.06, fp) * ends
            return _mix(base, np.full(3, 0.9, np.float32), plate)
        if m == S.CAR_CABIN:
            phase, length = param[:, 0], param[:, 1]
            paint = tex["paint"].sample(u + phase, v + phase, fp)
            base = colour * (0.88 + 0.08 * paint)[:, None]
            glass = (0.08 + 0.12 * np.clip(v / (2 * half[:, 1] + 1e-6), 0, 1))[:, None] * \
                np.array([0.9, 1.0, 1.1], np.float32) + 0.06 * paint[:, None]
            pillar_u = np.where(axis == 0, half[:, 2], half[:, 0]) - np.abs(u)
            window = np.clip((pillar_u - 0.12) / fp + 0.5, 0, 1) * (v > 0.06) * (axis != 1)
            return _mix(base, glass, window.astype(np.float32))
        if m == S.CARGO:
            t = tex["concrete"].sample(u, v, fp)
            base = colour * (0.9 + 0.08 * t)[:, None]
            stripe = _coverage(v - 0.5, 0.12, fp)
            return _mix(base, np.array([0.7, 0.1, 0.1], np.float32), stripe)
        if m == S.METAL:
            t = tex["paint"].sample(u * 3, v, fp)
            return colour * (0.85 + 0.15 * t)[:, None]
        if m == S.TRUNK:
            t = tex["plaster"].sample(u * 4, v * 2, fp)
            return colour * (0.8 + 0.2 * t)[:, None]
        if m in (S.CANOPY, S.HEDGE):
            phase = param[:, 0]
            t = tex["leaves"].sample(u + phase, v + phase, fp)
            return colour * (0.75 + 0.35 * t)[:, None]
        if m == S.CLOTHES:
            phase = param[:, 0]
            top = 2 * half[:, 1]
            skin = (v > top - 0.25)[:, None]
            upper = (v > 0.85)[:, None]
            lower = (colour * 0.4 + np.array([0.05, 0.05, 0.12], np.float32))
            out = np.where(upper, colour, lower)
            return np.where(skin, np.array([0.78, 0.60, 0.48], np.float32), out)
        if m == S.SIGN:
            return colour * np.where(side, 1.0, 0.5)[:, None]
        if m == S.SIGNAL:
            lit = param[:, 0]
            slot = np.clip(np.floor((v / (2 * half[:, 1])) * 3), 0, 2)
            lamp = np.clip((0.11 - np.hypot(u, np.mod(v, 0.3) - 0.15)) / fp + 0.5, 0, 1) * (axis == 2)
            on = slot == 2 - lit
            lamp_colour = np.array([[0.1, 0.9, 0.2], [0.95, 0.7, 0.1], [0.95, 0.1, 0.05]], np.float32)[slot.astype(int)]
            lamp_colour = np.where(on[:, None], lamp_colour, lamp_colour * 0.2)
            return _mix(colour, lamp_colour, lamp)
        return colour

    # -- sky -----------------------------------------------------------------------------------
    def sky(self, d: np.ndarray) -> np.ndarray:
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        elev = np.clip(-dn[:, 1], -0.2, 1.0)
        az = np.arctan2(dn[:, 0], dn[:, 2])
        w = np.clip(elev, 0, 1) ** 0.6
        base = _mix(self.light.sky_horizon[None].astype(np.float32).repeat(len(d), 0),
                    self.light.sky_zenith.astype(np.float32), w)
        fp = np.full(len(d), 60.0 / self.cam.fx, np.float32)
        clouds = self.tex["clouds"].sample(az * 60.0, elev * 60.0 / np.maximum(elev + 0.15, 0.15), fp)
        cover = np.clip(clouds * 0.6, 0, 0.8)
        return _mix(base, np.array([0.92, 0.93, 0.95], np.float32), cover)


def _nearest_index(positions: np.ndarray, x: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(positions, x), 1, len(positions) - 1)
    left = positions[i - 1]
    right = positions[i]
    return np.where(np.abs(x - left) <= np.abs(right - x), i - 1, i)


def shade_frame(shader: Shader, hits: Hits, boxes: Boxes, cam_to_map: np.ndarray,
                rays_cam: np.ndarray, exposure: float) -> RenderedFrame:
    """Assemble the outputs of one frame from its hits."""
    cam = shader.cam
    img, label, dyn, obj, depth, points = shade_rays(shader, hits, boxes, cam_to_map, rays_cam, exposure)
    h, w = cam.height, cam.width
    return RenderedFrame(rgb=img.reshape(h, w, 3), semantic=label.reshape(h, w), dynamic=dyn.reshape(h, w),
                         depth=depth.reshape(h, w), object_id=obj.reshape(h, w), points=points.reshape(h, w, 3))


def shade_pixels(shader: Shader, hits: Hits, boxes: Boxes, cam_to_map: np.ndarray, rays_cam: np.ndarray,
                 exposure: float, pixels: np.ndarray) -> np.ndarray:
    """The RGB (K, 3) uint8 of the rays ``pixels`` (flat indices) alone: every ray is shaded on
    its own, so these are the values a whole frame would give them."""
    sub = Hits(t=hits.t[pixels], kind=hits.kind[pixels], box=hits.box[pixels], face=hits.face[pixels])
    return shade_rays(shader, sub, boxes, cam_to_map, rays_cam[pixels], exposure)[0]


def shade_rays(shader: Shader, hits: Hits, boxes: Boxes, cam_to_map: np.ndarray, rays_cam: np.ndarray,
               exposure: float):
    """Per ray: RGB uint8 (N, 3), label, moving mask, object id, depth and hit point."""
    cam = shader.cam
    R, o = cam_to_map[:3, :3], cam_to_map[:3, 3]
    d = rays_cam @ R.T
    n = len(d)
    dnorm = np.linalg.norm(d, axis=1)
    p = o[None] + d * np.where(np.isfinite(hits.t), hits.t, 0.0)[:, None]
    dist = hits.t * dnorm
    rgb = np.empty((n, 3), np.float32)
    label = np.full(n, S.SKY, np.uint8)
    dyn = np.zeros(n, np.uint8)
    obj = np.zeros(n, np.int32)
    light = shader.light

    g = hits.kind == 1
    if g.any():
        cos_inc = np.abs(d[g, 1]) / dnorm[g]
        fp = dist[g] / cam.fx / np.sqrt(np.maximum(cos_inc, 0.02))
        col, lab = shader.ground(p[g], fp)
        shade = light.ambient + (1 - light.ambient) * max(0.0, -light.sun[1])
        rgb[g] = col * shade
        label[g] = lab
    b = hits.kind == 2
    if b.any():
        idx = hits.box[b]
        fp = dist[b] / cam.fx * 1.3
        col, normal = shader.boxes(boxes, idx, hits.face[b], p[b], fp)
        lambert = np.clip(normal @ light.sun, 0.0, 1.0)
        rgb[b] = col * (light.ambient + (1 - light.ambient) * lambert)[:, None]
        label[b] = boxes.label[idx]
        dyn[b] = np.where(boxes.moving[idx], 255, 0)
        obj[b] = boxes.obj[idx]
    hit = g | b
    haze = 1.0 - np.exp(-np.where(hit, dist, 0.0) / light.haze_distance)
    rgb[hit] = _mix(rgb[hit], light.sky_horizon.astype(np.float32), haze[hit].astype(np.float32))
    sky = ~hit
    if sky.any():
        rgb[sky] = shader.sky(d[sky])
    img = np.clip(rgb * (exposure * 255.0), 0, 255).astype(np.uint8)
    depth = np.where(hit, hits.t, np.inf).astype(np.float32)
    points = np.where(hit[:, None], p, np.nan)
    return img, label, dyn, obj, depth, points
