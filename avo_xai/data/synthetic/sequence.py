"""One synthetic driving sequence: world, ego motion, traffic, lighting and frame rendering."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from avo_xai.data.synthetic.city import build_city, populate
from avo_xai.data.synthetic.noise import smooth_noise
from avo_xai.data.synthetic.raycast import PinholeCamera, cast
from avo_xai.data.synthetic.render import Lighting, RenderedFrame, Shader, shade_frame
from avo_xai.data.synthetic.route import drive, plan_route
from avo_xai.data.synthetic.scene import Boxes
from avo_xai.data.synthetic.textures import make_texture_bank
from avo_xai.data.synthetic.traffic import agent_boxes, plan_traffic

FAR = 240.0  # metres: render distance (haze hides the cut)
FRAME_RATE = 10.0  # Hz, as KITTI
FOCAL_PER_WIDTH = 0.58  # fx / image width: KITTI's colour camera (718.856 / 1241)


@dataclass(frozen=True)
class SequenceSpec:
    """Everything that determines a sequence: the same spec renders byte-identical frames."""

    seq: str
    n_frames: int
    height: int = 128
    width: int = 416
    seed: int = 0
    traffic: float = 1.0  # traffic density multiplier

    def camera(self) -> PinholeCamera:
        f = FOCAL_PER_WIDTH * self.width
        return PinholeCamera(fx=f, fy=f, cx=(self.width - 1) / 2.0, cy=(self.height - 1) / 2.0,
                             width=self.width, height=self.height)


def _exposure_schedule(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Slow auto-exposure drift plus rare bursts of over-exposure (saturated frames)."""
    gain = 1.0 + smooth_noise(rng, n, 60, 0.12)
    saturated = np.zeros(n, bool)
    t = int(rng.integers(40, 200))
    while t < n:
        length = int(rng.integers(3, 9))
        peak = float(rng.uniform(2.0, 3.2))
        ramp = np.sin(np.linspace(0, np.pi, length + 2)[1:-1])
        seg = slice(t, min(n, t + length))
        gain[seg] *= 1.0 + (peak - 1.0) * ramp[: seg.stop - seg.start]
        saturated[seg] = ramp[: seg.stop - seg.start] > 0.5
        t += length + int(rng.integers(150, 400))
    return gain, saturated


class SyntheticSequence:
    """The world of one sequence; :meth:`render` draws any frame on demand."""

    def __init__(self, spec: SequenceSpec) -> None:
        self.spec = spec
        root = np.random.SeedSequence([int(spec.seed), int(spec.seq), 0xA70])
        layout, route_s, drive_s, traffic_s, tex_s, light_s = (np.random.default_rng(s) for s in root.spawn(6))
        streets_x, streets_z = build_city(layout, n_streets=2 * int(spec.n_frames * 1.5 / 70.0) + 8)
        self.route = plan_route(route_s, streets_x, streets_z, length=spec.n_frames * 1.5 + 50.0)
        self.ego = drive(drive_s, self.route, spec.n_frames)
        seen = self.route.path.xz[self.route.path.s <= self.ego.s[-1] + FAR]
        self.city = populate(layout, streets_x, streets_z, seen)
        self.agents = plan_traffic(traffic_s, self.route, self.ego, streets_x, streets_z,
                                   first_obj=int(self.city.boxes.obj.max(initial=0)) + 1,
                                   density=spec.traffic)
        self.camera = spec.camera()
        self._rays = self.camera.rays()
        el = light_s.uniform(np.radians(25), np.radians(60))
        az = light_s.uniform(-np.pi, np.pi)
        lighting = Lighting(
            sun=np.array([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)]),
            ambient=float(light_s.uniform(0.45, 0.6)),
            sky_horizon=np.array([0.80, 0.84, 0.88]) * light_s.uniform(0.95, 1.05),
            sky_zenith=np.array([0.35, 0.52, 0.80]) * light_s.uniform(0.9, 1.1),
            haze_distance=float(light_s.uniform(260.0, 420.0)),
        )
        self.exposure, self.saturated = _exposure_schedule(light_s, spec.n_frames)
        self.shader = Shader(self.city, make_texture_bank(tex_s), lighting, self.camera)
        self._static_xz = self.city.boxes.center[:, [0, 2]]
        self._static_radius = np.hypot(self.city.boxes.half[:, 0], self.city.boxes.half[:, 2])

    def __len__(self) -> int:
        return self.spec.n_frames

    @functools.cached_property
    def poses(self) -> np.ndarray:
        """KITTI ground truth: camera-to-world poses relative to the first frame, (N, 4, 4)."""
        c = self.ego.cam_to_map
        first_inv = np.linalg.inv(c[0])
        return first_inv[None] @ c

    @property
    def path_length(self) -> float:
        p = self.poses[:, :3, 3]
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    def boxes_at(self, frame: int) -> Boxes:
        """Static boxes within render distance plus the traffic present at ``frame``."""
        cam = self.ego.cam_to_map[frame]
        centre = cam[[0, 2], 3]
        d = np.hypot(*(self._static_xz - centre).T) - self._static_radius
        fwd = cam[[0, 2], 2]
        ahead = (self._static_xz - centre) @ fwd > -self._static_radius - 5.0
        static = self.city.boxes.take(np.flatnonzero((d < FAR) & ahead))
        return Boxes.concat([static, agent_boxes(self.agents, frame, centre, FAR)])

    def render(self, frame: int) -> RenderedFrame:
        if not 0 <= frame < len(self):
            raise IndexError(f"frame {frame} outside 0:{len(self)}")
        boxes = self.boxes_at(frame)
        cam_to_map = self.ego.cam_to_map[frame]
        hits = cast(cam_to_map, self.camera, self._rays, boxes, FAR)
        return shade_frame(self.shader, hits, boxes, cam_to_map, self._rays, float(self.exposure[frame]))

    def calib_rows(self) -> dict[str, np.ndarray]:
        """KITTI calib.txt rows: all colour/gray cameras share the intrinsics; image_2 is the
        rendered camera and sits at camera 0 (no offset), the stereo partners 0.54 m right."""
        K = self.camera.K
        mono = np.hstack([K, np.zeros((3, 1))])
        stereo = mono.copy()
        stereo[0, 3] = -K[0, 0] * 0.54
        tr = np.array([[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27]], float)
        return {"P0": mono, "P1": stereo, "P2": mono, "P3": stereo, "Tr": tr}
