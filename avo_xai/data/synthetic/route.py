"""The ego route through the street grid and the car's motion along it.

The route is a chain of grid edges; its lane path keeps to the rightmost lane and rounds each
turn with a circular fillet. Speed follows per-street targets, slows for curvature (lateral
acceleration limit), stops at some intersections (with the cross traffic flowing) and obeys
acceleration limits. Pitch follows longitudinal acceleration and road undulation, roll the
lateral acceleration: the small pitch and roll of a real car.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from avo_xai.data.synthetic.city import LANE_WIDTH, Street
from avo_xai.data.synthetic.noise import lowpass, smooth_noise

CAMERA_HEIGHT = 1.65  # metres above the road, as KITTI's camera 0
ACCEL = 0.014  # m / frame^2 (1.4 m/s^2 at 10 Hz)
DECEL = 0.024
LATERAL_ACCEL = 0.035
MAX_SPEED = 1.55  # m / frame (56 km/h at 10 Hz)

DIRECTIONS = [(1, 0), (0, 1), (-1, 0), (0, -1)]  # grid steps: +x, +z, -x, -z


@dataclass
class Node:
    """A route intersection: grid indices, how the route leaves it, where it is on the path."""

    i: int
    j: int
    turn: str  # "straight", "left", "right", or "start"
    s_enter: float = 0.0  # path length where the car reaches the stop line
    s_exit: float = 0.0  # path length where it has left the intersection box
    stop: int = 0  # frames to wait at the stop line (0: no stop)


@dataclass
class LanePath:
    """A densely sampled planar path (x, z) with arc length, heading and curvature."""

    xz: np.ndarray
    s: np.ndarray
    heading: np.ndarray  # yaw: direction (sin yaw, cos yaw)
    curvature: np.ndarray  # signed, 1/m

    @classmethod
    def from_points(cls, xz: np.ndarray) -> LanePath:
        d = np.diff(xz, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        keep = np.concatenate([[True], seg > 1e-9])
        xz = xz[keep]
        d = np.diff(xz, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        s = np.concatenate([[0.0], np.cumsum(seg)])
        tangent = np.gradient(xz, s, axis=0)
        heading = np.unwrap(np.arctan2(tangent[:, 0], tangent[:, 1]))
        curvature = np.gradient(heading, s)
        return cls(xz=xz, s=s, heading=heading, curvature=curvature)

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (N, 2) and heading at arc lengths ``s`` (clamped to the path)."""
        s = np.clip(s, 0.0, self.s[-1])
        x = np.interp(s, self.s, self.xz[:, 0])
        z = np.interp(s, self.s, self.xz[:, 1])
        return np.stack([x, z], axis=-1), np.interp(s, self.s, self.heading), np.interp(s, self.s, self.curvature)


@dataclass
class EgoMotion:
    """Per-frame state of the ego car and the camera pose (camera to map)."""

    s: np.ndarray
    speed: np.ndarray  # m / frame
    xz: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    height: np.ndarray
    stopped: np.ndarray  # bool
    cam_to_map: np.ndarray  # (N, 4, 4)


@dataclass
class Route:
    nodes: list[Node]
    path: LanePath  # the ego lane
    streets: list[tuple[int, int]] = field(default_factory=list)  # (axis, index) per edge
    directions: list[int] = field(default_factory=list)  # index into DIRECTIONS per edge
    edge_s: list[tuple[float, float]] = field(default_factory=list)  # path span of each edge


def _right_of(d: tuple[int, int]) -> np.ndarray:
    """Unit vector to the right of a travel direction (x right, y down, z forward frame)."""
    return np.array([d[1], -d[0]], dtype=float)


def plan_route(rng: np.random.Generator, streets_x: list[Street], streets_z: list[Street],
               length: float) -> Route:
    """A random walk on the grid (no U-turns, mostly straight) at least ``length`` metres long."""
    nx, nz = len(streets_x), len(streets_z)
    i, j = nx // 2, nz // 2
    d = int(rng.integers(4))
    nodes = [Node(i, j, "start")]
    edges: list[int] = []
    total = 0.0
    while total < length + 200.0:
        di, dj = DIRECTIONS[d]
        ni, nj = i + di, j + dj
        if not (0 < ni < nx - 1 and 0 < nj < nz - 1):
            # turn before leaving the grid (never a U-turn: that is two quarter turns)
            prev = edges[-1] if edges else d
            options = [(prev + 1) % 4, (prev + 3) % 4]
            d = options[int(rng.integers(2))] if d == prev else ({0, 1, 2, 3} - {d, prev, (prev + 2) % 4}).pop()
            continue
        edges.append(d)
        total += abs(streets_x[ni].pos - streets_x[i].pos) + abs(streets_z[nj].pos - streets_z[j].pos)
        i, j = ni, nj
        r = rng.random()
        turn = "straight" if r < 0.65 else ("left" if r < 0.825 else "right")
        nodes.append(Node(i, j, turn))
        d = {"straight": d, "left": (d + 1) % 4, "right": (d + 3) % 4}[turn]
    # the travel directions are what they are; recompute each node's turn from its edges
    for k in range(1, len(nodes) - 1):
        a, b = edges[k - 1], edges[k]
        nodes[k].turn = "straight" if a == b else ("right" if b == (a + 3) % 4 else "left")
    nodes[-1].turn = "straight"
    return _lane_path(rng, nodes, edges, streets_x, streets_z)


def _lane_path(rng, nodes: list[Node], edges: list[int], sx: list[Street], sz: list[Street]) -> Route:
    def node_xz(n: Node) -> np.ndarray:
        return np.array([sx[n.i].pos, sz[n.j].pos])

    def street_of(k: int) -> tuple[Street, tuple[int, int]]:
        a, b = nodes[k], nodes[k + 1]
        if a.i == b.i:  # moving along z: a north-south street at X = sx[i]
            return sx[a.i], (0, a.i)
        return sz[a.j], (1, a.j)

    def lane_offset(k: int) -> float:
        st, _ = street_of(k)
        return st.lanes * LANE_WIDTH - LANE_WIDTH / 2.0  # centre of the outermost lane

    pts: list[np.ndarray] = []
    cursor = node_xz(nodes[0]) + _right_of(DIRECTIONS[edges[0]]) * lane_offset(0)
    cursor = cursor + np.array(DIRECTIONS[edges[0]], float) * 20.0  # start mid-block
    for k in range(len(edges)):
        f1 = np.array(DIRECTIONS[edges[k]], float)
        r1 = _right_of(DIRECTIONS[edges[k]])
        node = nodes[k + 1]
        last = k == len(edges) - 1
        if last or node.turn == "straight":
            end = node_xz(node) + r1 * lane_offset(k)
            _append_line(pts, cursor, end)
            cursor = end
            continue
        f2 = np.array(DIRECTIONS[edges[k + 1]], float)
        r2 = _right_of(DIRECTIONS[edges[k + 1]])
        q = node_xz(node) + r1 * lane_offset(k) + r2 * lane_offset(k + 1)
        radius = float(rng.uniform(5.5, 7.5) if node.turn == "right" else rng.uniform(11.0, 15.0))
        t1, t2 = q - f1 * radius, q + f2 * radius
        _append_line(pts, cursor, t1)
        side = r1 if node.turn == "right" else -r1
        centre = t1 + side * radius
        a0 = np.arctan2(*(t1 - centre)[::-1])
        a1 = np.arctan2(*(t2 - centre)[::-1])
        da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
        n = max(8, int(abs(da) * radius / 0.1))
        ang = a0 + da * np.linspace(0, 1, n)
        pts.append(centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=-1))
        cursor = t2
    path = LanePath.from_points(np.concatenate(pts))
    route = Route(nodes=nodes, path=path, directions=list(edges))
    route.streets = [street_of(k)[1] for k in range(len(edges))]
    # where each intersection is entered (stop line) and left, in path length; the route may
    # cross an intersection twice, so each node is searched after the previous one
    cursor_k = 0
    for node in nodes[1:]:
        rel = path.xz[cursor_k:] - node_xz(node)
        inside = (np.abs(rel[:, 0]) < sx[node.i].half_width + 1.0) & (np.abs(rel[:, 1]) < sz[node.j].half_width + 1.0)
        if not inside.any():
            node.s_enter = node.s_exit = float(path.s[-1])
            continue
        first = int(np.argmax(inside))
        run = np.argmin(inside[first:]) if not inside[first:].all() else len(inside) - first
        node.s_enter = float(path.s[cursor_k + first])
        node.s_exit = float(path.s[cursor_k + first + max(run - 1, 0)])
        cursor_k += first + max(run, 1)
    starts = [0.0] + [n.s_exit for n in nodes[1:-1]]
    ends = [n.s_enter for n in nodes[1:]]
    route.edge_s = list(zip(starts, ends))
    return route


def _append_line(pts: list[np.ndarray], a: np.ndarray, b: np.ndarray) -> None:
    n = max(2, int(np.hypot(*(b - a)) / 0.1))
    pts.append(a + (b - a) * np.linspace(0, 1, n, endpoint=False)[:, None])


def drive(rng: np.random.Generator, route: Route, n_frames: int, stop_probability: float = 0.2) -> EgoMotion:
    """Simulate the ego car along the route for ``n_frames`` frames (10 Hz)."""
    path = route.path
    grid = path.s
    v_lim = np.full_like(grid, 1.2)
    for (a, b) in route.edge_s:  # a target speed per street, kept into the next intersection
        v_lim[(grid >= a) & (grid <= b + 30)] = rng.uniform(0.95, 1.55)
    v_lim = np.minimum(v_lim * (1.0 + smooth_noise(rng, len(grid), 400, 0.06)), MAX_SPEED)
    curvature_limit = np.sqrt(LATERAL_ACCEL / np.maximum(np.abs(path.curvature), 1e-6))
    v_lim = np.minimum(v_lim, curvature_limit)
    ds = np.diff(grid, append=grid[-1])
    for k in range(len(grid) - 2, -1, -1):  # braking ahead of curves
        v_lim[k] = min(v_lim[k], np.sqrt(v_lim[k + 1] ** 2 + 2 * DECEL * ds[k]))
    for node in route.nodes[1:]:
        if rng.random() < stop_probability:
            node.stop = int(rng.integers(10, 45))
    stops = [(n.s_enter - 1.0, n.stop) for n in route.nodes[1:] if n.stop > 0]

    s = np.zeros(n_frames)
    v = np.zeros(n_frames)
    stopped = np.zeros(n_frames, bool)
    cur_s, cur_v = 0.0, float(rng.uniform(0.3, 1.2))
    wait = 0
    stop_k = 0
    for t in range(n_frames):
        s[t], v[t] = cur_s, cur_v
        while stop_k < len(stops) and stops[stop_k][0] < cur_s - 0.5:
            stop_k += 1  # passed (e.g. the start lay beyond it)
        if wait > 0:
            wait -= 1
            stopped[t] = True
            cur_v = 0.0
            if wait == 0:
                stop_k += 1
            continue
        allow = max(float(np.interp(cur_s, grid, v_lim)), 0.0)
        target = None
        if stop_k < len(stops):
            target = stops[stop_k][0]
            allow = min(allow, np.sqrt(2 * DECEL * max(target - cur_s, 0.0)))
        new_v = min(cur_v + ACCEL, allow)
        new_v = max(new_v, cur_v - 2.0 * DECEL)  # physical braking limit
        nxt = cur_s + new_v
        if target is not None and nxt >= target - 0.05 and new_v < 0.25:
            nxt, new_v = target, 0.0
            wait = stops[stop_k][1]
        cur_v = nxt - cur_s
        cur_s = nxt
    # actual per-frame speed is the displacement to the next frame
    speed = np.diff(s, append=s[-1] + v[-1])
    accel = np.gradient(speed)
    xz, heading, curvature = path.at(s)
    # lane keeping: the driver wanders within the lane (offset std 0.4 m over ~10 m), which keeps
    # the heading, and so the yaw rate, moving as on real roads (KITTI's median |yaw rate| is
    # about 0.003 rad a frame); bounded to stay clear of the lane lines
    lateral = 0.9 * np.tanh(smooth_noise(rng, len(grid), 100, 0.4) / 0.9)  # a soft bound: no kinks
    lat = np.interp(s, grid, lateral)
    dlat = np.interp(s, grid, np.gradient(lateral, grid))
    right = np.stack([np.cos(heading), -np.sin(heading)], axis=-1)
    xz = xz + right * lat[:, None]
    yaw = heading + np.arctan(dlat)  # drifting right (dlat > 0) turns the nose right
    undulation = smooth_noise(rng, len(grid), 150, 0.0035)
    pitch = 0.35 * lowpass(accel, 3) + np.interp(s, grid, undulation) + smooth_noise(rng, n_frames, 6, 0.0008)
    # body roll follows the lateral acceleration with the lag of the suspension (no roll-rate spikes
    # where a straight meets an arc)
    roll = lowpass(-0.3 * speed**2 * curvature, 3) + smooth_noise(rng, n_frames, 8, 0.0012)
    height = CAMERA_HEIGHT + smooth_noise(rng, n_frames, 5, 0.006) * (speed > 0.05)
    # road vibration: the camera shakes with the car (pitch, roll, bounce, sway), more with speed;
    # sized so that the per-frame se(3) spread comes near KITTI's ground truth (about half of it)
    shake = 0.1 + 0.9 * np.clip(speed / 0.6, 0.0, 1.0)
    pitch = pitch + shake * smooth_noise(rng, n_frames, 1, 0.003)
    roll = roll + shake * smooth_noise(rng, n_frames, 1, 0.0025)
    height = height + shake * smooth_noise(rng, n_frames, 1, 0.012)
    xz = xz + right * (shake * smooth_noise(rng, n_frames, 1, 0.015))[:, None]
    cam = np.tile(np.eye(4), (n_frames, 1, 1))
    cam[:, :3, :3] = rotation_yaw_pitch_roll(yaw, pitch, roll)
    cam[:, 0, 3] = xz[:, 0]
    cam[:, 1, 3] = -height
    cam[:, 2, 3] = xz[:, 1]
    return EgoMotion(s=s, speed=speed, xz=xz, yaw=yaw, pitch=pitch, roll=roll, height=height,
                     stopped=stopped, cam_to_map=cam)


def rotation_yaw_pitch_roll(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """R = Ry(yaw) Rx(pitch) Rz(roll) for a camera with x right, y down, z forward."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    n = np.broadcast(yaw, pitch, roll).shape
    ry = np.zeros(n + (3, 3)); ry[..., 0, 0] = cy; ry[..., 0, 2] = sy; ry[..., 1, 1] = 1; ry[..., 2, 0] = -sy; ry[..., 2, 2] = cy
    rx = np.zeros(n + (3, 3)); rx[..., 0, 0] = 1; rx[..., 1, 1] = cp; rx[..., 1, 2] = -sp; rx[..., 2, 1] = sp; rx[..., 2, 2] = cp
    rz = np.zeros(n + (3, 3)); rz[..., 0, 0] = cr; rz[..., 0, 1] = -sr; rz[..., 1, 0] = sr; rz[..., 1, 1] = cr; rz[..., 2, 2] = 1
    return ry @ rx @ rz
