"""The built-in synthetic world: geometry, labels, moving objects, determinism, layout."""

from __future__ import annotations

import filecmp
from pathlib import Path

import numpy as np
import pytest

from avo_xai.data import builtin
from avo_xai.data.kitti import KittiOdometry
from avo_xai.data.synthetic import SequenceSpec, SyntheticSequence, write_sequence
from avo_xai.data.synthetic import scene as S
from avo_xai.data.synthetic.raycast import _CORNERS
from avo_xai.data.synthetic.traffic import MOVING_SPEED

SPEC = SequenceSpec(seq="07", n_frames=40, seed=13)


@pytest.fixture(scope="module")
def world() -> SyntheticSequence:
    return SyntheticSequence(SPEC)


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    write_sequence(SPEC, root, workers=2, progress=False)
    return root


def _project(P_cam: np.ndarray, pose: np.ndarray, X_world: np.ndarray) -> np.ndarray:
    """KITTI projection of world points (N, 3) into pixels with pose = camera-to-world."""
    Xc = (X_world - pose[:3, 3]) @ pose[:3, :3]
    uvw = Xc @ P_cam[:, :3].T + P_cam[:, 3]
    return uvw[:, :2] / uvw[:, 2:3], Xc[:, 2]


def test_hit_points_reproject_to_their_pixels_through_written_poses_and_calibration(world, written):
    """Every surface point the renderer drew, taken to KITTI world coordinates, projects through
    poses/07.txt and calib.txt P2 back onto the pixel it was drawn at."""
    seq = KittiOdometry(written).sequence("07")
    P2 = seq.calib.projection("image_2")
    first = world.ego.cam_to_map[0]
    for frame in (0, 17, 39):
        fr = world.render(frame)
        hit = np.isfinite(fr.depth)
        pts_map = fr.points[hit]
        pts_world = (pts_map - first[:3, 3]) @ first[:3, :3]  # inv(C0) applied to points
        uv, depth = _project(P2, seq.poses[frame], pts_world)
        v, u = np.nonzero(hit)
        assert np.abs(uv[:, 0] - u).max() < 1e-3
        assert np.abs(uv[:, 1] - v).max() < 1e-3
        assert np.allclose(depth, fr.depth[hit], rtol=1e-4)


def test_known_pole_lands_where_drawn(world):
    """A pole's axis at 2 m height, projected with the camera pose, hits that pole's pixels."""
    boxes = world.city.boxes
    cam = world.camera
    checked = 0
    for frame in range(0, SPEC.n_frames, 6):
        fr = world.render(frame)
        pose = world.ego.cam_to_map[frame]
        poles = np.flatnonzero(boxes.label == S.POLE)
        X = boxes.center[poles].copy()
        X[:, 1] = -2.0  # 2 m above the road, on the pole's axis
        Xc = (X - pose[:3, 3]) @ pose[:3, :3]
        ok = (Xc[:, 2] > 2.0) & (Xc[:, 2] < 40.0)
        u = cam.fx * Xc[:, 0] / Xc[:, 2] + cam.cx
        v = cam.fy * Xc[:, 1] / Xc[:, 2] + cam.cy
        ok &= (u > 1) & (u < cam.width - 2) & (v > 1) & (v < cam.height - 2)
        for k in np.flatnonzero(ok):
            ui, vi = int(round(u[k])), int(round(v[k]))
            if fr.depth[vi, ui] < Xc[k, 2] - 0.5:
                continue  # something in front of the pole
            assert fr.object_id[vi, ui] == boxes.obj[poles[k]]
            assert fr.semantic[vi, ui] == S.POLE
            checked += 1
    assert checked >= 3


def _brute_force_labels(world: SyntheticSequence, frame: int, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest surface of each ray against every box and the ground, without any culling."""
    boxes = world.boxes_at(frame)
    pose = world.ego.cam_to_map[frame]
    R, o = pose[:3, :3], pose[:3, 3]
    d = world._rays[pixels] @ R.T
    best = np.full(len(d), np.inf)
    label = np.full(len(d), S.SKY)
    down = d[:, 1] > 0
    tg = np.where(down, -o[1] / np.where(down, d[:, 1], 1), np.inf)
    tg[tg > 240.0] = np.inf
    best = np.minimum(best, tg)
    label[np.isfinite(tg)] = -1  # ground: road, sidewalk or terrain
    for b in range(len(boxes)):
        c, s = np.cos(boxes.yaw[b]), np.sin(boxes.yaw[b])
        rot = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])  # map -> box frame
        ol = rot @ (o - boxes.center[b])
        dl = d @ rot.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-boxes.half[b] - ol) / dl
            t2 = (boxes.half[b] - ol) / dl
        tn = np.nanmax(np.minimum(t1, t2), axis=1)
        tf = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tn <= tf) & (tn > 0.1) & (tn < 240.0) & (tn < best)
        best[hit] = tn[hit]
        label[hit] = boxes.label[b]
    return label, best


def test_labels_follow_depth_order_of_an_uncurled_brute_force_cast(world):
    """Culling and z-buffering must not change which surface is nearest: the semantic label of
    each pixel equals the label of the nearest surface found by testing every box."""
    rng = np.random.default_rng(0)
    for frame in (5, 20, 35):
        fr = world.render(frame)
        pixels = rng.choice(world.camera.width * world.camera.height, 3000, replace=False)
        expected, depth = _brute_force_labels(world, frame, pixels)
        got = fr.semantic.reshape(-1)[pixels].astype(int)
        ground = expected == -1
        assert np.all(np.isin(got[ground], [S.ROAD, S.SIDEWALK, S.TERRAIN]))
        agree = np.mean(got[~ground] == expected[~ground])
        assert agree > 0.999, f"frame {frame}: only {agree:.4f} of box pixels agree"
        finite = np.isfinite(depth)
        assert np.allclose(fr.depth.reshape(-1)[pixels][finite], depth[finite], rtol=1e-4)


def _agent_pose(agent, frame):
    c, s = np.cos(agent.yaw[frame]), np.sin(agent.yaw[frame])
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    t = np.array([agent.xz[frame, 0], 0.0, agent.xz[frame, 1]])
    return R, t


def test_dynamic_mask_marks_exactly_the_moving_agents_and_they_break_ego_motion(world):
    """The mask is the set of pixels of agents moving at that frame; following each such
    pixel's surface point with its object's motion lands on that object in the next frame,
    whereas the static-world prediction (ego-motion only) does not."""
    agents = {a.obj: a for a in world.agents}
    cam = world.camera
    frames_with_motion, objects_breaking_ego_motion = 0, 0
    for frame in range(0, SPEC.n_frames - 1, 3):
        fr = world.render(frame)
        moving_ids = [o for o, a in agents.items() if np.isfinite(a.xz[frame, 0]) and a.speed[frame] > MOVING_SPEED]
        expected = np.isin(fr.object_id, moving_ids) & (fr.object_id > 0)
        assert np.array_equal(fr.dynamic > 0, expected)
        if expected.sum() == 0:
            continue
        frames_with_motion += 1
        nxt = world.render(frame + 1)
        pose1 = world.ego.cam_to_map[frame + 1]

        def proj(P):
            Xc = (P - pose1[:3, 3]) @ pose1[:3, :3]
            return np.stack([cam.fx * Xc[:, 0] / Xc[:, 2] + cam.cx, cam.fy * Xc[:, 1] / Xc[:, 2] + cam.cy], 1), Xc[:, 2]

        for o in np.unique(fr.object_id[expected]):
            ys, xs = np.nonzero(fr.object_id == o)
            X = fr.points[ys, xs]
            R0, t0 = _agent_pose(agents[o], frame)
            R1, t1 = _agent_pose(agents[o], frame + 1)
            X_true = ((X - t0) @ R0) @ R1.T + t1
            assert np.all(np.linalg.norm(X_true - X, axis=1) > MOVING_SPEED * 0.9)
            uv_true, z_true = proj(X_true)
            uv_static, _ = proj(X)
            ui, vi = np.round(uv_true).astype(int).T
            inside = (ui >= 0) & (ui < cam.width) & (vi >= 0) & (vi < cam.height) & (z_true > 0.5)
            ui, vi, z_true = ui[inside], vi[inside], z_true[inside]
            visible = np.abs(nxt.depth[vi, ui] - z_true) < 0.3  # not hidden behind something nearer
            if visible.sum() >= 20:  # the object is there (within a pixel: silhouettes round)
                padded = np.pad(nxt.object_id, 1)
                near = np.stack([padded[vi[visible] + 1 + dv, ui[visible] + 1 + du]
                                 for dv in (-1, 0, 1) for du in (-1, 0, 1)])
                assert np.mean((near == o).any(axis=0)) > 0.95
            err = np.linalg.norm(uv_static - uv_true, axis=1)
            if len(X) >= 30 and np.median(err) > 0.5:
                objects_breaking_ego_motion += 1
    assert frames_with_motion >= 5
    assert objects_breaking_ego_motion >= 3


def test_same_spec_gives_byte_identical_files_whatever_the_worker_count(tmp_path):
    spec = SequenceSpec(seq="03", n_frames=8, height=64, width=208, seed=5)
    write_sequence(spec, tmp_path / "a", workers=1, progress=False)
    write_sequence(spec, tmp_path / "b", workers=2, progress=False)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 4 * 8 + 4  # images, semantics, masks, instances + calib, times, info, poses
    for rel in files:
        assert filecmp.cmp(tmp_path / "a" / rel, tmp_path / "b" / rel, shallow=False), rel
    other = SequenceSpec(seq="03", n_frames=8, height=64, width=208, seed=6)
    write_sequence(other, tmp_path / "c", workers=1, progress=False)
    assert not filecmp.cmp(tmp_path / "a/sequences/03/image_2/000004.png",
                           tmp_path / "c/sequences/03/image_2/000004.png", shallow=False)


def test_written_layout_reads_as_kitti(written):
    seq = KittiOdometry(written).sequence("07")
    assert seq.camera == "image_2" and seq.n_frames == SPEC.n_frames
    assert seq.image_size == (128, 416)
    assert seq.poses.shape == (SPEC.n_frames, 4, 4) and np.allclose(seq.poses[0], np.eye(4))
    assert set(seq.aux_folders()) == {"semantic", "dynamic", "instances"}
    assert len(seq.times) == SPEC.n_frames and np.isclose(seq.times[1] - seq.times[0], 0.1)
    sem = np.stack([seq.load_aux("semantic", i) for i in range(0, SPEC.n_frames, 4)])
    assert set(np.unique(sem)) <= {S.ROAD, S.SIDEWALK, S.BUILDING, S.POLE, S.TRAFFIC_LIGHT,
                                   S.TRAFFIC_SIGN, S.VEGETATION, S.TERRAIN, S.SKY, S.PERSON,
                                   S.CAR, S.TRUCK, S.BUS}
    assert {S.ROAD, S.BUILDING, S.SKY} <= set(np.unique(sem))
    dyn = np.stack([seq.load_aux("dynamic", i) for i in range(SPEC.n_frames)])
    assert set(np.unique(dyn)) <= {0, 255}
    # instance masks: 16-bit object ids, 0 on ground and sky, one id per object on the boxes
    inst = np.stack([seq.load_aux("instances", i) for i in range(0, SPEC.n_frames, 4)])
    assert inst.dtype == np.uint16
    ground_or_sky = np.isin(sem, [S.ROAD, S.SIDEWALK, S.TERRAIN, S.SKY])
    assert (inst[ground_or_sky] == 0).all() and (inst[~ground_or_sky] > 0).all()
    for i in np.unique(inst[inst > 0])[:20]:  # an object has one class
        assert len(np.unique(sem[inst == i])) == 1
    rgb = seq.load_rgb(3)
    assert rgb.dtype == np.uint8 and rgb.std() > 20  # textured, not flat


def test_motion_is_kitti_like(world):
    long = SyntheticSequence(builtin.builtin_spec("07"))
    speed = long.ego.speed
    assert speed.max() <= 1.6 and speed.min() >= 0.0
    assert long.ego.stopped.sum() > 0  # it stops somewhere
    assert 0.7 < speed.mean() < 1.2
    rel = np.linalg.inv(long.poses[:-1]) @ long.poses[1:]
    yaw_rate = np.degrees(np.abs(np.arctan2(rel[:, 0, 2], rel[:, 2, 2])))
    assert yaw_rate.max() > 3.0  # turns
    pitch = np.degrees(np.abs(long.ego.pitch))
    roll = np.degrees(np.abs(long.ego.roll))
    assert 0.05 < pitch.max() < 3.0 and 0.05 < roll.max() < 3.0
    # driving straight, the heading wanders smoothly with the driver: it does not jitter
    flat = np.abs(long.route.path.at(long.ego.s)[2]) < 1e-6  # curvature zero at the frame
    straight = flat[:-1] & flat[1:] & (speed[:-1] > 0.5)  # the whole step lies on a straight
    both = straight[:-1] & straight[1:]
    assert both.sum() > 100
    signed = np.degrees(np.arctan2(rel[:, 0, 2], rel[:, 2, 2]))
    change = np.abs(np.diff(signed)[both])  # degrees per frame, frame to frame
    assert np.median(change) < 0.03 and np.percentile(change, 99) < 0.3
    assert 0.002 < np.median(np.abs(np.radians(signed))) < 0.01  # yet it keeps moving, like KITTI's
    # the camera moves forward along its own optical axis (z), as a car-mounted camera does
    assert np.all(rel[speed[:-1] > 0.3, 2, 3] > 0.25)


def test_exposure_stays_physical_for_short_and_long_sequences():
    from avo_xai.data.synthetic.sequence import _exposure_schedule

    for n in (5, 40, 1000):
        gain, _ = _exposure_schedule(np.random.default_rng(n), n)
        assert 0.5 < gain.min() and gain.max() < 3.5


def test_saturated_frames_clip(world):
    long = SyntheticSequence(SequenceSpec(seq="05", n_frames=400, seed=3))
    frame = int(np.flatnonzero(long.saturated)[0])
    bright = long.render(frame).rgb
    normal = long.render(max(0, frame - 12)).rgb
    assert (bright == 255).mean() > 0.2 > (normal == 255).mean()


def test_builtin_split_mirrors_kitti():
    assert set(builtin.TRAIN_SEQUENCES) == {"00", "01", "02", "08", "09"}
    assert set(builtin.TEST_SEQUENCES) == {"03", "04", "05", "06", "07", "10"}
    assert builtin.BUILTIN_FRAMES["07"] >= 150
    for seq in builtin.TEST_SEQUENCES:
        world = SyntheticSequence(builtin.builtin_spec(seq))
        assert world.path_length >= 100.0, seq
    with pytest.raises(Exception, match="no sequence 13"):
        builtin.builtin_spec("13")


def test_builtin_cache_honours_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(builtin.CACHE_ENV, str(tmp_path))
    assert builtin.builtin_dir().is_relative_to(tmp_path)
    assert builtin.builtin_summaries()["07"] is None


def test_synth_cli_end_to_end(tmp_path, capsys):
    from avo_xai.cli.main import main

    rc = main(["synth", "--out", str(tmp_path / "d"), "--seqs", "04,05", "--frames", "5",
               "--size", "64x208", "--workers", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "sequence 04: 5 frames" in out and "frames/s" in out
    assert KittiOdometry(tmp_path / "d").sequences() == ["04", "05"]
    assert main(["synth", "--out", str(tmp_path / "e"), "--size", "big"]) == 1
    assert "HEIGHTxWIDTH" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


def test_corner_table_is_a_cube():
    assert _CORNERS.shape == (8, 3) and np.all(np.abs(_CORNERS) == 1)


def test_denser_traffic_worlds_hold_more_moving_agents_and_live_apart(tmp_path, monkeypatch):
    """``train --extra-seeds SEEDxK``: K scales the moving traffic of that world (the same
    streets and drive), and the denser world is cached in a folder of its own."""
    monkeypatch.setenv(builtin.CACHE_ENV, str(tmp_path))
    moving = {}
    for k in (0.0, 1.0, 3.0):
        world = SyntheticSequence(builtin.builtin_spec("07", seed=2029, traffic=k))
        moving[k] = sum(int((a.speed > MOVING_SPEED).sum()) for a in world.agents)  # agent-frames in motion
    assert moving[0.0] < moving[1.0] < moving[3.0]
    assert moving[3.0] > 2 * moving[1.0]
    dirs = {builtin.builtin_dir(2029), builtin.builtin_dir(2029, 3.0), builtin.builtin_dir(2029, 2.5)}
    assert len(dirs) == 3 and builtin.builtin_dir(2029) == builtin.builtin_dir(2029, 1.0)
    with pytest.raises(Exception, match="between 0 and"):
        builtin.builtin_spec("07", traffic=9.0)


def test_extra_seeds_parse_traffic_multipliers():
    from avo_xai.cli.train_cmd import parse_worlds
    from avo_xai.errors import AvoXaiError

    assert parse_worlds("2027,2029x2.5") == [(2027, 1.0), (2029, 2.5)]
    for bad in ("2027,abc", "2029x", "2029x-1", "2029x9"):
        with pytest.raises(AvoXaiError, match="--extra-seeds"):
            parse_worlds(bad)
