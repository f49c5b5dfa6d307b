"""A city of straight streets on an irregular grid, with blocks of buildings, sidewalks, trees,
poles, signs and parked cars: the static part of the built-in world."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avo_xai.data.synthetic import scene as S
from avo_xai.data.synthetic.scene import BoxBuilder, Boxes

LANE_WIDTH = 3.3
PARKING_WIDTH = 2.2

FACADE_COLOURS = np.array([
    [0.78, 0.74, 0.66], [0.70, 0.62, 0.52], [0.62, 0.60, 0.58], [0.80, 0.78, 0.74],
    [0.66, 0.48, 0.40], [0.55, 0.56, 0.60], [0.84, 0.80, 0.62], [0.50, 0.44, 0.40],
    [0.74, 0.70, 0.78], [0.60, 0.66, 0.62],
], dtype=np.float32)
CAR_COLOURS = np.array([
    [0.85, 0.85, 0.86], [0.10, 0.10, 0.12], [0.55, 0.56, 0.58], [0.62, 0.08, 0.08],
    [0.10, 0.20, 0.50], [0.90, 0.90, 0.92], [0.30, 0.32, 0.34], [0.75, 0.62, 0.20],
    [0.15, 0.35, 0.20], [0.45, 0.30, 0.22],
], dtype=np.float32)


@dataclass(frozen=True)
class Street:
    """A straight street. ``axis`` 0 runs north-south at X = pos; axis 1 runs east-west at Z = pos."""

    axis: int
    pos: float
    lanes: int  # lanes per direction
    parking: float  # width of the parking strip on each side (0: none)
    sidewalk: float
    trees: bool

    @property
    def half_road(self) -> float:
        return self.lanes * LANE_WIDTH + self.parking

    @property
    def half_width(self) -> float:
        return self.half_road + self.sidewalk

    def lane_offset(self, lane: int) -> float:
        """Distance from the centre line to the centre of lane ``lane`` (0 = innermost)."""
        return (lane + 0.5) * LANE_WIDTH


@dataclass
class City:
    """Streets along both axes plus every static box of the world."""

    streets_x: list[Street]  # axis 0, sorted by X
    streets_z: list[Street]  # axis 1, sorted by Z
    boxes: Boxes
    xs: np.ndarray  # positions of streets_x
    zs: np.ndarray
    half_road_x: np.ndarray
    half_road_z: np.ndarray
    half_width_x: np.ndarray
    half_width_z: np.ndarray
    lanes_x: np.ndarray
    lanes_z: np.ndarray

    def streets(self, axis: int) -> list[Street]:
        return self.streets_x if axis == 0 else self.streets_z


def _make_streets(rng: np.random.Generator, axis: int, count: int) -> list[Street]:
    gaps = rng.uniform(70.0, 125.0, size=count - 1)
    positions = np.concatenate([[0.0], np.cumsum(gaps)])
    positions -= positions[count // 2]
    streets = []
    for p in positions:
        lanes = 2 if rng.random() < 0.3 else 1
        parking = PARKING_WIDTH if rng.random() < 0.75 else 0.0
        streets.append(Street(axis=axis, pos=float(p), lanes=lanes, parking=parking,
                              sidewalk=float(rng.uniform(2.5, 4.5)), trees=bool(rng.random() < 0.55)))
    return streets


class _CityBuilder:
    """Populates the blocks next to a corridor of interest (the ego route) with static boxes."""

    def __init__(self, rng: np.random.Generator, streets_x: list[Street], streets_z: list[Street]):
        self.rng = rng
        self.sx, self.sz = streets_x, streets_z
        self.b = BoxBuilder()
        self.next_obj = 1

    def obj(self) -> int:
        self.next_obj += 1
        return self.next_obj - 1

    # -- blocks --------------------------------------------------------------------------------
    def block(self, i: int, j: int) -> None:
        """Fill the block between streets_x[i], streets_x[i+1], streets_z[j], streets_z[j+1]."""
        x0 = self.sx[i].pos + self.sx[i].half_width
        x1 = self.sx[i + 1].pos - self.sx[i + 1].half_width
        z0 = self.sz[j].pos + self.sz[j].half_width
        z1 = self.sz[j + 1].pos - self.sz[j + 1].half_width
        if x1 - x0 < 10 or z1 - z0 < 10:
            return
        if self.rng.random() < 0.12:
            self.park(x0, x1, z0, z1)
            return
        # four facades rows: (start, end, fixed coordinate, inward normal, along-axis)
        for side in range(4):
            self.building_row(x0, x1, z0, z1, side)

    def building_row(self, x0, x1, z0, z1, side: int) -> None:
        rng = self.rng
        along_x = side in (0, 1)  # rows along the south/north edges run along X
        a0, a1 = (x0, x1) if along_x else (z0, z1)
        depth_room = (z1 - z0) if along_x else (x1 - x0)
        a = a0
        while a < a1 - 4:
            width = float(rng.uniform(8.0, 28.0))
            width = min(width, a1 - a)
            if rng.random() < 0.12:  # a gap between buildings, with vegetation
                gap = float(rng.uniform(4.0, 10.0))
                self.gap_vegetation(a, min(a + gap, a1), side, x0, x1, z0, z1)
                a += gap
                continue
            setback = float(rng.choice([0.0, 0.0, 0.0, rng.uniform(0.5, 4.0)]))
            depth = float(min(rng.uniform(9.0, 20.0), depth_room / 2.0 - setback))
            if depth < 4:
                a += width
                continue
            height = float(rng.choice([rng.uniform(6.0, 14.0), rng.uniform(12.0, 26.0)], p=[0.6, 0.4]))
            mid = a + width / 2.0
            if side == 0:
                x, z = mid, z0 + setback + depth / 2.0
            elif side == 1:
                x, z = mid, z1 - setback - depth / 2.0
            elif side == 2:
                x, z = x0 + setback + depth / 2.0, mid
            else:
                x, z = x1 - setback - depth / 2.0, mid
            size = (width, height, depth) if along_x else (depth, height, width)
            colour = FACADE_COLOURS[rng.integers(len(FACADE_COLOURS))] * rng.uniform(0.85, 1.1)
            floor_h = rng.uniform(2.9, 3.6)
            spacing = rng.uniform(2.4, 4.2)
            win_w = spacing * rng.uniform(0.35, 0.6)
            self.b.add(x, z, size, 0.0, S.BUILDING, S.FACADE, self.obj(), np.clip(colour, 0, 1),
                       param=(floor_h, spacing, win_w, rng.uniform(0, 100)))
            if setback > 1.5 and rng.random() < 0.5:
                self.hedge(a, a + width, side, x0, x1, z0, z1, setback)
            a += width

    def gap_vegetation(self, a, b, side, x0, x1, z0, z1) -> None:
        rng = self.rng
        for _ in range(int(rng.integers(1, 3))):
            c = rng.uniform(a, b)
            inset = rng.uniform(2.0, 8.0)
            x, z = self._point_on_side(side, c, inset, x0, x1, z0, z1)
            self.tree(x, z)

    def hedge(self, a, b, side, x0, x1, z0, z1, setback) -> None:
        x, z = self._point_on_side(side, (a + b) / 2.0, 0.5, x0, x1, z0, z1)
        length = b - a
        size = (length, 1.0, 0.8) if side in (0, 1) else (0.8, 1.0, length)
        self.b.add(x, z, size, 0.0, S.VEGETATION, S.HEDGE, self.obj(), (0.20, 0.38, 0.16),
                   param=(self.rng.uniform(0, 100), 0, 0, 0))

    @staticmethod
    def _point_on_side(side, along, inset, x0, x1, z0, z1):
        if side == 0:
            return along, z0 + inset
        if side == 1:
            return along, z1 - inset
        if side == 2:
            return x0 + inset, along
        return x1 - inset, along

    def park(self, x0, x1, z0, z1) -> None:
        rng = self.rng
        n = int((x1 - x0) * (z1 - z0) / 180.0)
        for _ in range(n):
            self.tree(rng.uniform(x0 + 2, x1 - 2), rng.uniform(z0 + 2, z1 - 2))

    def tree(self, x: float, z: float) -> None:
        rng = self.rng
        o = self.obj()
        trunk_h = float(rng.uniform(2.0, 3.2))
        self.b.add(x, z, (0.35, trunk_h, 0.35), 0.0, S.VEGETATION, S.TRUNK, o, (0.36, 0.27, 0.18))
        w = float(rng.uniform(2.5, 5.0))
        self.b.add(x, z, (w, float(rng.uniform(2.5, 4.5)), w * rng.uniform(0.8, 1.2)),
                   float(rng.uniform(0, np.pi / 2)), S.VEGETATION, S.CANOPY, o,
                   np.array([0.22, 0.40, 0.14]) * rng.uniform(0.8, 1.2),
                   param=(rng.uniform(0, 100), 0, 0, 0), base=trunk_h - 0.3)

    # -- street furniture ----------------------------------------------------------------------
    def street_furniture(self, st: Street, a0: float, a1: float, crossings: np.ndarray,
                         cross_half: np.ndarray) -> None:
        """Poles, signs, trees and parked cars along a street between along-coordinates a0..a1,
        kept clear of the crossings (positions of the cross streets and their half widths)."""
        rng = self.rng

        def clear(a: float, margin: float) -> bool:
            return bool(np.all(np.abs(crossings - a) > cross_half + margin))

        def at(a: float, lateral: float) -> tuple[float, float]:
            return (st.pos + lateral, a) if st.axis == 0 else (a, st.pos + lateral)

        yaw_along = 0.0 if st.axis == 0 else np.pi / 2.0
        for sign in (-1.0, 1.0):
            a = a0 + rng.uniform(0, 20)
            while a < a1:  # poles (street lights), some with a sign
                if clear(a, 1.0):
                    x, z = at(a, sign * (st.half_road + 0.45))
                    o = self.obj()
                    h = float(rng.uniform(5.5, 8.0))
                    self.b.add(x, z, (0.22, h, 0.22), 0.0, S.POLE, S.METAL, o, (0.45, 0.46, 0.47))
                    if rng.random() < 0.3:
                        sx, sz = at(a, sign * (st.half_road + 0.45) - sign * 0.3)
                        self.b.add(sx, sz, (0.05, 0.6, 0.6) if st.axis == 1 else (0.6, 0.6, 0.05),
                                   0.0, S.TRAFFIC_SIGN, S.SIGN, o,
                                   [(0.8, 0.1, 0.1), (0.1, 0.25, 0.7), (0.9, 0.8, 0.1)][rng.integers(3)],
                                   base=2.2)
                a += float(rng.uniform(22.0, 40.0))
            if st.trees:
                a = a0 + rng.uniform(0, 10)
                while a < a1:
                    if clear(a, 2.0):
                        x, z = at(a, sign * (st.half_road + st.sidewalk * 0.65))
                        self.tree(x, z)
                    a += float(rng.uniform(8.0, 16.0))
            if st.parking > 0:
                a = a0 + rng.uniform(0, 6)
                while a < a1:
                    length = float(rng.uniform(3.9, 4.9))
                    if clear(a, 6.0) and rng.random() < 0.65:
                        x, z = at(a, sign * (st.half_road - PARKING_WIDTH / 2.0 + 0.1))
                        yaw = yaw_along + (np.pi if rng.random() < 0.2 else 0.0)
                        yaw += float(rng.normal(0, 0.02))
                        add_car(self.b, self.obj(), x, z, yaw, length, CAR_COLOURS[rng.integers(len(CAR_COLOURS))],
                                float(rng.uniform(0, 100)), moving=False)
                    a += length + float(rng.uniform(0.8, 4.0))

    def traffic_lights(self, sx: Street, sz: Street) -> None:
        for cx in (-1, 1):
            for cz in (-1, 1):
                if self.rng.random() < 0.5:
                    continue
                x = sx.pos + cx * (sx.half_road + 0.6)
                z = sz.pos + cz * (sz.half_road + 0.6)
                o = self.obj()
                self.b.add(x, z, (0.18, 3.2, 0.18), 0.0, S.POLE, S.METAL, o, (0.3, 0.3, 0.3))
                self.b.add(x, z, (0.32, 0.9, 0.32), 0.0, S.TRAFFIC_LIGHT, S.SIGNAL, o,
                           (0.08, 0.08, 0.08), param=(self.rng.integers(3), 0, 0, 0), base=3.2)


def add_car(builder: BoxBuilder, obj: int, x: float, z: float, yaw: float, length: float,
            colour, phase: float, moving: bool) -> None:
    """A car as two boxes (body and cabin) sharing one object id."""
    width = 1.8
    builder.add(x, z, (width, 0.95, length), yaw, S.CAR, S.CAR_BODY, obj, colour,
                param=(phase, length, 0, 0), moving=moving)
    back = -0.12 * length
    cx, cz = x + np.sin(yaw) * back, z + np.cos(yaw) * back
    builder.add(cx, cz, (width * 0.9, 0.55, length * 0.55), yaw, S.CAR, S.CAR_CABIN, obj, colour,
                param=(phase, length, 0, 0), base=0.95, moving=moving)


def build_city(rng: np.random.Generator, n_streets: int = 14) -> tuple[list[Street], list[Street]]:
    """Draw the street grid (no boxes yet: they are placed along the route, see populate)."""
    return _make_streets(rng, 0, n_streets), _make_streets(rng, 1, n_streets)


def populate(rng: np.random.Generator, streets_x: list[Street], streets_z: list[Street],
             route_xz: np.ndarray, corridor: float = 170.0) -> City:
    """Fill the blocks and streets within ``corridor`` metres of the route with static boxes."""
    cb = _CityBuilder(rng, streets_x, streets_z)
    xs = np.array([s.pos for s in streets_x])
    zs = np.array([s.pos for s in streets_z])
    lo = route_xz.min(axis=0) - corridor
    hi = route_xz.max(axis=0) + corridor
    sub = route_xz[:: max(1, len(route_xz) // 2000)]

    def near(x: float, z: float, r: float) -> bool:
        return bool(np.min(np.hypot(sub[:, 0] - x, sub[:, 1] - z)) < r)

    for i in range(len(xs) - 1):
        for j in range(len(zs) - 1):
            cx, cz = (xs[i] + xs[i + 1]) / 2.0, (zs[j] + zs[j + 1]) / 2.0
            radius = corridor + 0.5 * np.hypot(xs[i + 1] - xs[i], zs[j + 1] - zs[j])
            if lo[0] - 130 < cx < hi[0] + 130 and lo[1] - 130 < cz < hi[1] + 130 and near(cx, cz, radius):
                cb.block(i, j)
    for axis, streets, cross, cross_streets in ((0, streets_x, zs, streets_z), (1, streets_z, xs, streets_x)):
        cross_half = np.array([s.half_width for s in cross_streets])
        for st in streets:
            along = sub[:, 1] if axis == 0 else sub[:, 0]
            lateral = sub[:, 0] if axis == 0 else sub[:, 1]
            close = np.abs(lateral - st.pos) < corridor
            if not close.any():
                continue
            a0, a1 = along[close].min() - corridor, along[close].max() + corridor
            cb.street_furniture(st, a0, a1, cross, cross_half)
    for i, sx in enumerate(streets_x):
        for j, sz in enumerate(streets_z):
            if near(sx.pos, sz.pos, 60.0):
                cb.traffic_lights(sx, sz)
    return City(
        streets_x=streets_x, streets_z=streets_z, boxes=cb.b.build(), xs=xs, zs=zs,
        half_road_x=np.array([s.half_road for s in streets_x]),
        half_road_z=np.array([s.half_road for s in streets_z]),
        half_width_x=np.array([s.half_width for s in streets_x]),
        half_width_z=np.array([s.half_width for s in streets_z]),
        lanes_x=np.array([s.lanes for s in streets_x]),
        lanes_z=np.array([s.lanes for s in streets_z]),
    )
