"""Scene primitives shared by the city builder, the traffic model and the ray caster.

Map frame: X east, Y down, Z north (the KITTI camera convention, so that camera poses need no
axis swap); the ground is the plane Y = 0 and heights are negative Y. Every solid is a box that
stands on the ground (or floats at a given height) with a yaw about the vertical axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Cityscapes label ids (https://www.cityscapes-dataset.com/): the built-in semantics.
ROAD, SIDEWALK, BUILDING, POLE, TRAFFIC_LIGHT, TRAFFIC_SIGN = 7, 8, 11, 17, 19, 20
VEGETATION, TERRAIN, SKY, PERSON, CAR, TRUCK, BUS = 21, 22, 23, 24, 26, 27, 28

# Box materials: how the renderer shades a face.
FACADE, CAR_BODY, CAR_CABIN, METAL, TRUNK, CANOPY, HEDGE, CLOTHES, SIGN, SIGNAL, BUS_BODY, CARGO = range(12)


@dataclass
class Boxes:
    """A set of yaw-rotated boxes; row k is one box. Arrays share their first dimension."""

    center: np.ndarray  # (N, 3) map frame
    half: np.ndarray  # (N, 3) half extents along the box's own x (right), y (down), z (forward)
    yaw: np.ndarray  # (N,) rotation about +Y; the box's z axis points to (sin yaw, 0, cos yaw)
    label: np.ndarray  # (N,) Cityscapes label id
    material: np.ndarray  # (N,) one of the materials above
    obj: np.ndarray  # (N,) object id (several boxes can form one object)
    color: np.ndarray  # (N, 3) base colour, RGB in [0, 1]
    param: np.ndarray  # (N, 4) material parameters (window grid, phase, ...)
    moving: np.ndarray  # (N,) bool: the object moves at this frame

    @classmethod
    def empty(cls) -> Boxes:
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int32),
                   np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 3), np.float32),
                   np.zeros((0, 4), np.float32), np.zeros(0, bool))

    def __len__(self) -> int:
        return len(self.yaw)

    @staticmethod
    def concat(parts: list[Boxes]) -> Boxes:
        parts = [p for p in parts if len(p)] or [Boxes.empty()]
        return Boxes(*(np.concatenate([getattr(p, f) for p in parts])
                       for f in Boxes.__dataclass_fields__))

    def take(self, index: np.ndarray) -> Boxes:
        return Boxes(*(getattr(self, f)[index] for f in Boxes.__dataclass_fields__))


class BoxBuilder:
    """Accumulates boxes one at a time (building the static city), then freezes to arrays."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, x: float, z: float, size: tuple[float, float, float], yaw: float, label: int,
            material: int, obj: int, color, param=(0.0, 0.0, 0.0, 0.0), base: float = 0.0,
            moving: bool = False) -> None:
        """Add a box of (width, height, length) whose bottom is ``base`` metres above ground."""
        w, h, length = size
        center = (x, -(base + h / 2.0), z)
        self.rows.append((center, (w / 2.0, h / 2.0, length / 2.0), yaw, label, material, obj,
                          tuple(color), tuple(param), moving))

    def build(self) -> Boxes:
        if not self.rows:
            return Boxes.empty()
        c, h, yaw, label, mat, obj, color, param, moving = zip(*self.rows)
        return Boxes(np.array(c, float), np.array(h, float), np.array(yaw, float),
                     np.array(label, np.int32), np.array(mat, np.int32), np.array(obj, np.int32),
                     np.array(color, np.float32), np.array(param, np.float32),
                     np.array(moving, bool))
