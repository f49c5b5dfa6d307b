"""Moving traffic whose motion is independent of the camera: oncoming cars, cars overtaking in
the inner lane, lead cars in the ego lane, cross traffic (buses and trucks among it) that flows
while the ego waits at a stop line, and pedestrians. Each agent is a trajectory over all frames;
the renderer turns it into boxes frame by frame, and the agent is 'moving' where its speed is
above a few centimetres a frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avo_xai.data.synthetic import scene as S
from avo_xai.data.synthetic.city import CAR_COLOURS, Street, add_car
from avo_xai.data.synthetic.noise import smooth_noise
from avo_xai.data.synthetic.route import DIRECTIONS, EgoMotion, Route
from avo_xai.data.synthetic.scene import BoxBuilder, Boxes

MOVING_SPEED = 0.03  # m / frame: slower than this counts as standing still


@dataclass
class Agent:
    kind: str  # car, bus, truck, person
    obj: int
    xz: np.ndarray  # (N, 2) per frame (NaN where absent)
    yaw: np.ndarray  # (N,)
    speed: np.ndarray  # (N,) m / frame
    length: float
    colour: np.ndarray
    phase: float


def _line_agent(kind, obj, street: Street, direction: int, lateral: float, along: np.ndarray,
                length: float, colour, phase) -> Agent:
    """An agent driving straight along a street line; ``along`` is its coordinate per frame."""
    if street.axis == 0:
        xz = np.stack([np.full_like(along, street.pos + lateral), along], axis=-1)
        yaw = 0.0 if direction > 0 else np.pi
    else:
        xz = np.stack([along, np.full_like(along, street.pos + lateral)], axis=-1)
        yaw = np.pi / 2 if direction > 0 else -np.pi / 2
    speed = np.abs(np.diff(along, append=2 * along[-1] - along[-2]))
    return Agent(kind, obj, xz, np.full(len(along), yaw), speed, length, np.asarray(colour), phase)


def _vehicle_kind(rng) -> tuple[str, float]:
    r = rng.random()
    if r < 0.78:
        return "car", float(rng.uniform(3.9, 4.9))
    if r < 0.9:
        return "bus", float(rng.uniform(10.0, 12.0))
    return "truck", float(rng.uniform(6.5, 9.0))


def _speed_profile(rng, n: int, mean: float) -> np.ndarray:
    """Per-frame speed that wanders around ``mean`` (never negative)."""
    return np.maximum(mean + smooth_noise(rng, n, 40, 0.08 * mean), 0.05)


def plan_traffic(rng: np.random.Generator, route: Route, ego: EgoMotion, streets_x: list[Street],
                 streets_z: list[Street], first_obj: int, density: float = 1.0) -> list[Agent]:
    """Agents around the ego for every frame of the sequence."""
    n = len(ego.s)
    agents: list[Agent] = []
    obj = first_obj

    def next_obj() -> int:
        nonlocal obj
        obj += 1
        return obj

    frames_on_edge = _frames_per_edge(route, ego)
    for k, (axis, idx) in enumerate(route.streets):
        frames = frames_on_edge[k]
        if len(frames) == 0:
            continue
        street = (streets_x if axis == 0 else streets_z)[idx]
        d = DIRECTIONS[route.directions[k]]
        direction = d[1] if axis == 0 else d[0]  # +1 when the ego drives towards +along
        along_ego = ego.xz[:, 1] if axis == 0 else ego.xz[:, 0]
        duration = len(frames)
        # oncoming cars in the lanes of the other direction, meeting the ego on this edge
        for _ in range(rng.poisson(density * duration / 30.0)):
            t_meet = int(rng.choice(frames))
            kind, length = _vehicle_kind(rng)
            lane = int(rng.integers(street.lanes))
            lateral = -direction * street.lane_offset(lane) if axis == 0 else direction * street.lane_offset(lane)
            v = _speed_profile(rng, n, rng.uniform(0.6, 1.4))
            along = along_ego[t_meet] - direction * _integrate_from(v, t_meet)
            agents.append(_line_agent(kind, next_obj(), street, -direction, lateral, along, length,
                                      CAR_COLOURS[rng.integers(len(CAR_COLOURS))], rng.uniform(0, 100)))
        # cars overtaking (or being overtaken) in the inner lane of a two-lane direction
        if street.lanes >= 2:
            for _ in range(rng.poisson(density * duration / 50.0)):
                t_meet = int(rng.choice(frames))
                kind, length = _vehicle_kind(rng)
                lateral = direction * street.lane_offset(0) if axis == 0 else -direction * street.lane_offset(0)
                v = _speed_profile(rng, n, max(0.3, ego.speed[t_meet] + rng.choice([-1, 1]) * rng.uniform(0.25, 0.6)))
                along = along_ego[t_meet] + direction * _integrate_from(v, t_meet)
                agents.append(_line_agent(kind, next_obj(), street, direction, lateral, along, length,
                                          CAR_COLOURS[rng.integers(len(CAR_COLOURS))], rng.uniform(0, 100)))
        # pedestrians on both sidewalks, some standing
        for _ in range(rng.poisson(density * duration / 30.0)):
            t_meet = int(rng.choice(frames))
            side = rng.choice([-1.0, 1.0])
            lateral = side * (street.half_road + street.sidewalk * rng.uniform(0.3, 0.7))
            walking = rng.random() < 0.7
            v = _speed_profile(rng, n, rng.uniform(0.09, 0.16)) if walking else np.zeros(n)
            heading = rng.choice([-1, 1])
            along = along_ego[t_meet] + direction * rng.uniform(5, 40) + heading * _integrate_from(v, t_meet)
            ag = _line_agent("person", next_obj(), street, heading, lateral, along, 0.35,
                             rng.uniform(0.1, 0.8, size=3), rng.uniform(0, 100))
            ag.speed = v if walking else np.zeros(n)
            agents.append(ag)
    agents += _cross_traffic(rng, route, ego, streets_x, streets_z, next_obj, density)
    agents += _lead_cars(rng, route, ego, next_obj, density)
    return agents


def _integrate_from(v: np.ndarray, t0: int) -> np.ndarray:
    """Signed travelled distance relative to frame t0 for per-frame speeds v."""
    c = np.concatenate([[0.0], np.cumsum(v[:-1])])
    return c - c[t0]


def _frames_per_edge(route: Route, ego: EgoMotion) -> list[np.ndarray]:
    out = []
    for a, b in route.edge_s:
        out.append(np.flatnonzero((ego.s >= a) & (ego.s <= b)))
    return out


def _cross_traffic(rng, route: Route, ego: EgoMotion, sx, sz, next_obj, density) -> list[Agent]:
    """Vehicles on the cross street of each intersection the ego reaches, timed so that they
    pass while the ego waits at the stop line, or well before or after it crosses."""
    n = len(ego.s)
    agents: list[Agent] = []
    for k, node in enumerate(route.nodes[1:], start=1):
        arriving = DIRECTIONS[route.directions[k - 1]]
        cross = sx[node.i] if arriving[0] != 0 else sz[node.j]  # perpendicular street
        centre_along = sz[node.j].pos if cross.axis == 0 else sx[node.i].pos
        t_in = np.flatnonzero(ego.s >= node.s_enter - 1.5)
        if len(t_in) == 0:
            continue
        t_in = int(t_in[0])
        t_out = np.flatnonzero(ego.s > node.s_exit)
        t_out = int(t_out[0]) if len(t_out) else n
        waiting = np.flatnonzero(ego.stopped[t_in:t_out]) + t_in
        windows = []
        if node.stop and len(waiting) > 8:
            windows += [int(t) for t in rng.choice(waiting[:-6], size=min(len(waiting) - 6, int(rng.integers(2, 6))), replace=False)]
        if node.turn == "straight":
            for _ in range(rng.poisson(density * 1.2)):
                t = t_in - int(rng.integers(25, 90))
                if t > 0:
                    windows.append(t)
        for t_cross in windows:
            kind, length = _vehicle_kind(rng)
            if node.stop and rng.random() < 0.35:
                kind, length = ("bus", float(rng.uniform(10.0, 12.0))) if rng.random() < 0.5 else ("truck", float(rng.uniform(6.5, 9.0)))
            direction = int(rng.choice([-1, 1]))
            lane = int(rng.integers(cross.lanes))
            off = cross.lane_offset(lane)
            lateral = direction * off if cross.axis == 0 else -direction * off
            v = _speed_profile(rng, n, rng.uniform(0.6, 1.2))
            along = centre_along + direction * _integrate_from(v, t_cross)
            agents.append(_line_agent(kind, next_obj(), cross, direction, lateral, along, length,
                                      CAR_COLOURS[rng.integers(len(CAR_COLOURS))], rng.uniform(0, 100)))
    return agents


def _lead_cars(rng, route: Route, ego: EgoMotion, next_obj, density) -> list[Agent]:
    """Cars ahead in the ego lane: their own speed, but never closer than a safe gap."""
    n = len(ego.s)
    agents = []
    path = route.path
    t = 0
    while t < n - 40:
        t += int(rng.integers(40, 200) / max(density, 0.1))
        if t >= n - 40:
            break
        life = int(rng.integers(60, 200))
        t1 = min(n, t + life)
        v = _speed_profile(rng, n, rng.uniform(0.7, 1.4))
        s_free = ego.s[t] + rng.uniform(12, 35) + _integrate_from(v, t)
        min_gap = 7.0 + 2.0 * ego.speed
        s_lead = np.maximum(s_free, ego.s + min_gap)
        s_lead = np.maximum.accumulate(s_lead)  # never drives backwards
        xz, heading, _ = path.at(s_lead)
        present = np.zeros(n, bool)
        present[t:t1] = True
        present &= s_lead < path.s[-1] - 5
        xz = np.where(present[:, None], xz, np.nan)
        speed = np.diff(s_lead, append=s_lead[-1])
        kind, length = ("car", float(rng.uniform(3.9, 4.9))) if rng.random() < 0.85 else ("truck", float(rng.uniform(6.5, 8.0)))
        agents.append(Agent(kind, next_obj(), xz, heading, speed, length,
                            CAR_COLOURS[rng.integers(len(CAR_COLOURS))], float(rng.uniform(0, 100))))
        t = t1
    return agents


def agent_boxes(agents: list[Agent], frame: int, centre: np.ndarray, radius: float) -> Boxes:
    """The boxes of the agents present near ``centre`` (x, z) at ``frame``."""
    b = BoxBuilder()
    for ag in agents:
        x, z = ag.xz[frame]
        if not np.isfinite(x) or abs(x - centre[0]) > radius or abs(z - centre[1]) > radius:
            continue
        yaw = float(ag.yaw[frame])
        moving = bool(ag.speed[frame] > MOVING_SPEED)
        if ag.kind == "car":
            add_car(b, ag.obj, x, z, yaw, ag.length, ag.colour, ag.phase, moving)
        elif ag.kind == "bus":
            b.add(x, z, (2.55, 3.1, ag.length), yaw, S.BUS, S.BUS_BODY, ag.obj, ag.colour,
                  param=(ag.phase, ag.length, 0, 0), moving=moving)
        elif ag.kind == "truck":
            cab = 2.3
            fx, fz = np.sin(yaw), np.cos(yaw)
            off = ag.length / 2 - cab / 2
            b.add(x + fx * off, z + fz * off, (2.4, 2.7, cab), yaw, S.TRUCK, S.CAR_CABIN, ag.obj,
                  ag.colour, param=(ag.phase, cab, 0, 0), moving=moving)
            b.add(x - fx * cab / 2, z - fz * cab / 2, (2.5, 3.3, ag.length - cab - 0.2), yaw, S.TRUCK,
                  S.CARGO, ag.obj, (0.85, 0.85, 0.82), param=(ag.phase, ag.length, 0, 0), moving=moving)
        else:
            b.add(x, z, (0.5, float(1.6 + (ag.phase % 1.0) * 0.3), 0.35), yaw, S.PERSON, S.CLOTHES,
                  ag.obj, ag.colour, param=(ag.phase, 0, 0, 0), moving=moving)
    return b.build()
