"""Synthetic logs: determinism, the expert stays on the road and never collides, scenario content, the stage."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dawam_core.config import ConfigError, from_dict
from pipeline.log import read_log
from pipeline.sources.synth import SCENARIOS, SynthConfig, generate_log, scenario_for, simulate
from pipeline.stages.synth import run_synth
from pipeline.types import OBJECT_TYPES, PACIFICA, AgentCol, DrivingCommand

SIM_CFG = SynthConfig(duration_s=6.0, camera=False)


def points_in_ring(pts: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon, (P, 2) x (n, 2) ring -> (P,) bool."""
    x, y = pts[:, :1], pts[:, 1:]
    x0, y0 = ring[None, :, 0], ring[None, :, 1]
    x1, y1 = np.roll(ring[:, 0], -1)[None], np.roll(ring[:, 1], -1)[None]
    crosses = (y0 > y) != (y1 > y)
    xi = x0 + (y - y0) * (x1 - x0) / np.where(y1 != y0, y1 - y0, 1e-12)
    return (np.sum(crosses & (x < xi), axis=1) % 2) == 1


def box_corners(cx, cy, yaw, length, width) -> np.ndarray:
    """(..., 4, 2) corners of boxes."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    dx = np.array([1, 1, -1, -1]) * np.asarray(length)[..., None] / 2
    dy = np.array([1, -1, -1, 1]) * np.asarray(width)[..., None] / 2
    return np.stack([np.asarray(cx)[..., None] + c * dx - s * dy, np.asarray(cy)[..., None] + s * dx + c * dy], -1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of one box (4, 2) against many (N, 4, 2) -> (N,) bool."""
    hit = np.ones(len(b), bool)
    for poly in (np.broadcast_to(a, b.shape), b):
        for i in range(4):
            e = poly[:, (i + 1) % 4] - poly[:, i]
            n = np.stack([-e[:, 1], e[:, 0]], -1)
            pa = np.einsum("nd,kd->nk", n, a)
            pb = np.einsum("nkd,nd->nk", b, n)
            hit &= ~((pa.max(1) <= pb.min(1)) | (pb.max(1) <= pa.min(1)))
    return hit


def cross2(u: np.ndarray, v: np.ndarray) -> float:
    return float(u[0] * v[1] - u[1] * v[0])


def ego_boxes(log):
    yaw = log.ego_yaw_rad
    cx = log.ego_xyz_m[:, 0] + PACIFICA.rear_axle_to_center_m * np.cos(yaw)
    cy = log.ego_xyz_m[:, 1] + PACIFICA.rear_axle_to_center_m * np.sin(yaw)
    return box_corners(cx, cy, yaw, PACIFICA.length_m, PACIFICA.width_m)


def test_config_validation():
    with pytest.raises(ValueError, match="scenarios"):
        SynthConfig(scenarios=("flying",))
    with pytest.raises(ConfigError, match="unknown config key"):
        from_dict(SynthConfig, {"durration_s": 3})
    assert from_dict(SynthConfig, {"duration_s": 4, "scenarios": ["curve"]}).scenarios == ("curve",)


def test_scenarios_cover_all_types():
    for seed in (0, 7):
        got = {scenario_for(seed, i, SIM_CFG) for i in range(len(SCENARIOS))}
        assert got == set(SCENARIOS)
    kinds = {simulate(3, i, SIM_CFG)[0].map_name for i in range(len(SCENARIOS))}
    assert kinds == {f"synth_{s}" for s in SCENARIOS}


def test_determinism_including_jpeg_bytes():
    cfg = SynthConfig(duration_s=3.0, image_width=128, image_height=64)
    a, b = generate_log(5, 2, cfg), generate_log(5, 2, cfg)
    for name in ("pose_time_ns", "ego_xyz_m", "ego_yaw_rad", "command", "image_time_ns"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    for name in ("time_ns", "frame_start", "track_id", "category", "state"):
        assert np.array_equal(getattr(a.agents, name), getattr(b.agents, name)), name
    assert a.image_jpeg == b.image_jpeg and len(a.image_jpeg) == len(a.pose_time_ns)
    assert [ln.lane_id for ln in a.map.lanes] == [ln.lane_id for ln in b.map.lanes]
    c = generate_log(5, 3, cfg)
    assert not np.array_equal(a.ego_xyz_m[:, :2], c.ego_xyz_m[:, :2])
    img = cv2.imdecode(np.frombuffer(a.image_jpeg[0], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (64, 128, 3)
    assert a.camera is not None and (a.camera.width, a.camera.height) == (128, 64)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ego_on_road_in_lanes_and_collision_free(seed):
    for i in range(len(SCENARIOS)):
        log, info = simulate(seed, i, SIM_CFG)
        n = len(log.pose_time_ns)
        assert n == 61 and np.all(np.diff(log.pose_time_ns) == 100_000_000)
        ego = ego_boxes(log)  # (T, 4, 2)
        pts = ego.reshape(-1, 2)
        inside = np.zeros(len(pts), bool)
        for p in log.map.drivable:
            inside |= points_in_ring(pts, p.xy)
        assert inside.all(), f"seed {seed} log {i} ({info['scenario']}): ego corner off the drivable area"
        # rear axle within its lane(s): distance to the nearest lane centreline below a lane half width + margin
        dense = []
        for ln in log.map.lanes:
            c = ln.center_xy
            t = np.linspace(0, 1, 20)[:, None]
            dense.append((c[:-1, None] * (1 - t[None]) + c[1:, None] * t[None]).reshape(-1, 2))
        centres = np.concatenate(dense)
        d = np.min(np.linalg.norm(log.ego_xyz_m[:, None, :2] - centres[None], axis=-1), axis=1)
        assert d.max() < 1.9, f"seed {seed} log {i}: ego {d.max():.2f} m from any lane centre"
        for f in range(log.agents.num_frames):
            tid, cat, st = log.agents.frame(f)
            assert set(cat.tolist()) <= set(OBJECT_TYPES)
            assert len(set(tid.tolist())) == len(tid)
            near = np.linalg.norm(st[:, :2] - ego[f].mean(0), axis=1) < 15
            boxes = box_corners(st[near, 0], st[near, 1], st[near, 3], st[near, 4], st[near, 5])
            hit = boxes_overlap(ego[f], boxes)
            assert not hit.any(), f"seed {seed} log {i} frame {f}: ego overlaps {tid[near][hit]}"


def test_agents_are_complete_and_varied():
    log, _ = simulate(1, 0, SynthConfig(duration_s=4.0, camera=False, scenarios=("junction_straight",)))
    ag = log.agents
    assert ag.num_frames == len(log.pose_time_ns) and np.array_equal(ag.time_ns, log.pose_time_ns)
    assert np.all(ag.state[:, AgentCol.LENGTH:AgentCol.HEIGHT + 1] > 0) and np.isfinite(ag.state).all()
    cats = set(ag.category.tolist())
    assert {"vehicle", "pedestrian"} <= cats
    assert all(t.split("_")[0] in ("veh", "ped", "cyc", "cone") for t in set(ag.track_id.tolist()))
    # moving vehicles: velocity matches the displacement between frames (map frame)
    tid0, _, st0 = ag.frame(10)
    tid1, _, st1 = ag.frame(11)
    common = np.intersect1d(tid0, tid1)
    i0 = np.searchsorted(tid0, common, sorter=np.argsort(tid0))
    i1 = np.searchsorted(tid1, common, sorter=np.argsort(tid1))
    s0, s1 = st0[np.argsort(tid0)[i0]], st1[np.argsort(tid1)[i1]]
    disp = (s1[:, :2] - s0[:, :2]) / 0.1
    moving = np.linalg.norm(s0[:, 7:9], axis=1) > 2.0
    assert moving.sum() >= 3
    np.testing.assert_allclose(disp[moving], s0[moving, 7:9], atol=1.5)


def test_map_structure():
    log, _ = simulate(0, 0, SynthConfig(duration_s=1.0, camera=False, scenarios=("turn_left",)))
    m = log.map
    layers = {p.layer for p in m.drivable}
    assert layers == {"ROADBLOCK", "INTERSECTION"}
    assert len(m.crosswalks) == 4 and all(c.layer == "CROSSWALK" for c in m.crosswalks)
    ids = {ln.lane_id for ln in m.lanes}
    junction = [ln for ln in m.lanes if ln.is_intersection]
    assert len(junction) >= 8
    for ln in m.lanes:
        assert set(ln.successors) <= ids and set(ln.predecessors) <= ids
        assert ln.left_xy.shape == ln.right_xy.shape == ln.center_xy.shape
        # the centreline runs between the boundaries and along the driving direction
        np.testing.assert_allclose((ln.left_xy + ln.right_xy) / 2, ln.center_xy, atol=1e-6)
    for ln in junction:
        assert len(ln.predecessors) == 1 and len(ln.successors) == 1
    # simple polygons: no two non-adjacent edges intersect
    for p in m.drivable:
        r = p.xy
        n = len(r)
        a, b = r, np.roll(r, -1, axis=0)
        for i in range(n):
            for j in range(i + 2, n):
                if i == 0 and j == n - 1:
                    continue
                d1 = cross2(b[i] - a[i], a[j] - a[i]), cross2(b[i] - a[i], b[j] - a[i])
                d2 = cross2(b[j] - a[j], a[i] - a[j]), cross2(b[j] - a[j], b[i] - a[j])
                assert not (d1[0] * d1[1] < 0 and d2[0] * d2[1] < 0), f"{p.poly_id} self-intersects"


def test_commands_turns_stops_and_pedestrians():
    cfg = SynthConfig(duration_s=14.0, camera=False)
    seen: dict[str, list] = {}
    for seed in (0, 1):
        for i in range(len(SCENARIOS)):
            log, info = simulate(seed, i, cfg)
            seen.setdefault(info["scenario"], []).append((log, info))
    assert any((lg.command == DrivingCommand.LEFT).any() for lg, _ in seen["turn_left"])
    assert any((lg.command == DrivingCommand.RIGHT).any() for lg, _ in seen["turn_right"])
    for lg, _ in seen["curve"] + seen["junction_straight"]:
        assert (lg.command == DrivingCommand.STRAIGHT).all()
    def speeds(lg):
        return np.linalg.norm(np.diff(lg.ego_xyz_m[:, :2], axis=0), axis=1) / 0.1

    # turning logs turn (heading change > 60 degrees) unless the ego is still yielding at the junction
    turned = []
    for name, sign in (("turn_left", 1.0), ("turn_right", -1.0)):
        for lg, _ in seen[name]:
            dyaw = sign * (np.unwrap(lg.ego_yaw_rad)[-1] - lg.ego_yaw_rad[0])
            turned.append(dyaw > np.deg2rad(60))
            assert turned[-1] or speeds(lg).min() < 0.5
    assert any(turned)
    assert any(info["lane_changes"] > 0 for _, info in seen["lane_change"])

    # stop behind a stopped car: the ego comes to rest
    assert all(speeds(lg)[-10:].max() < 0.5 for lg, _ in seen["stop_behind"])
    # pedestrian crossing: the ego slows down (yields) while a pedestrian walks across in front of it
    for lg, _ in seen["ped_crossing"]:
        v = speeds(lg)
        assert v.min() < 0.6 * v[:5].mean()
        tracks = {}
        for f in range(lg.agents.num_frames):
            tid, cat, st = lg.agents.frame(f)
            for t, c, s in zip(tid, cat, st):
                if c == "pedestrian":
                    tracks.setdefault(t, []).append(s[:2])
        assert max(np.linalg.norm(v[-1] - v[0]) for v in tracks.values()) > 3.0


def test_run_synth_writes_readable_resumable_identical(tmp_path: Path, capsys):
    cfg = SynthConfig(duration_s=2.0, image_width=96, image_height=48)
    c1 = run_synth(tmp_path / "a", num_logs=2, seed=11, cfg=cfg)
    assert c1["counts"]["logs"] == 2 and c1["counts"]["failed"] == 0 and "(2 written" in capsys.readouterr().err
    files = sorted((tmp_path / "a").glob("*.mcap"))
    assert [f.name for f in files] == ["synth_11_0000.mcap", "synth_11_0001.mcap"]
    assert (tmp_path / "a" / "manifest.json").exists()
    log = read_log(files[0])
    ref = generate_log(11, 0, cfg)
    assert log.log_id == ref.log_id
    np.testing.assert_allclose(log.ego_xyz_m, ref.ego_xyz_m, atol=1e-6)
    assert len(log.image_jpeg) == len(ref.image_jpeg)
    mtime = files[0].stat().st_mtime_ns
    c2 = run_synth(tmp_path / "a", num_logs=2, seed=11, cfg=cfg)
    assert "(0 written, 2 already there" in capsys.readouterr().err and files[0].stat().st_mtime_ns == mtime
    assert c2 == c1  # a resumed run writes the same manifest
    run_synth(tmp_path / "b", num_logs=2, seed=11, cfg=cfg)
    for f in files:
        assert f.read_bytes() == (tmp_path / "b" / f.name).read_bytes()


def test_agents_do_not_overlap_each_other():
    for i in range(len(SCENARIOS)):
        log, info = simulate(0, i, SIM_CFG)
        for f in range(0, log.agents.num_frames, 4):
            tid, _, st = log.agents.frame(f)
            c = box_corners(st[:, 0], st[:, 1], st[:, 3], st[:, 4], st[:, 5])
            for a in range(len(st)):
                near = np.flatnonzero(np.linalg.norm(st[:, :2] - st[a, :2], axis=1) < 12)
                near = near[near > a]
                hit = boxes_overlap(c[a], c[near]) if len(near) else np.zeros(0, bool)
                assert not hit.any(), f"log {i} ({info['scenario']}) frame {f}: {tid[a]} overlaps {tid[near][hit]}"
