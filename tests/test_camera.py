"""Front-camera renderer: pinhole geometry, what changes pixels and what does not, near-plane clipping."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.render.camera import FrontRenderer, default_camera, render_front_view, render_log_camera
from pipeline.types import AgentFrames, Lane, LogSegment, MapData, MapPolygon

W, H = 256, 128


def _road_map() -> MapData:
    """A 7 m wide road along +x from -60 to 200 m with a dashed centre line and solid edges."""
    road = MapPolygon("rb_0", np.array([[-60.0, 3.5], [200.0, 3.5], [200.0, -3.5], [-60.0, -3.5]]), "ROADBLOCK")
    x = np.linspace(-60, 200, 27)
    lane = Lane("l0", left_xy=np.column_stack([x, np.zeros_like(x)]),
                right_xy=np.column_stack([x, np.full_like(x, -3.5)]),
                center_xy=np.column_stack([x, np.full_like(x, -1.75)]), left_mark="DASHED_WHITE",
                right_mark="SOLID_WHITE")
    return MapData(drivable=(road,), lanes=(lane,), crosswalks=())


def _agent(x: float, y: float, length: float = 4.5, w: float = 1.9, h: float = 1.6, cat: str = "vehicle"):
    st = np.array([[x, y, h / 2, 0.0, length, w, h, 0.0, 0.0]])
    return np.array(["veh_000"]), np.array([cat]), st


NO_AGENTS = (np.zeros(0, str), np.zeros(0, str), np.zeros((0, 9)))
EGO = np.array([0.0, 0.0, 0.0])


def test_default_camera_geometry():
    cam = default_camera(512, 256)
    assert (cam.width, cam.height) == (512, 256)
    hfov = np.rad2deg(2 * np.arctan(256 / cam.K[0, 0]))
    assert 90.0 <= hfov <= 100.0
    np.testing.assert_allclose(cam.ego_from_cam[:3, 3], [1.5, 0.0, 1.6])
    # the optical axis (camera z) points along ego +x, camera x to ego -y (right), camera y down
    np.testing.assert_allclose(cam.ego_from_cam[:3, 2], [1, 0, 0])
    np.testing.assert_allclose(cam.ego_from_cam[:3, 0], [0, -1, 0])
    np.testing.assert_allclose(cam.ego_from_cam[:3, 1], [0, 0, -1])


def _project(cam, p_ego: np.ndarray) -> np.ndarray:
    p_cam = np.linalg.inv(cam.ego_from_cam) @ np.append(p_ego, 1.0)
    uv = cam.K @ p_cam[:3]
    return uv[:2] / uv[2]


def test_agent_ahead_changes_its_pixels_only():
    cam = default_camera(W, H)
    m = _road_map()
    base = render_front_view(cam, EGO, 0.0, m, NO_AGENTS)
    with_car = render_front_view(cam, EGO, 0.0, m, _agent(20.0, -1.75))
    assert base.shape == (H, W, 3) and base.dtype == np.uint8
    diff = np.abs(with_car.astype(int) - base.astype(int)).sum(axis=2) > 0
    u, v = _project(cam, np.array([20.0 - 2.25, -1.75, 0.8]))  # centre of the car's rear face
    assert diff[int(v), int(u)], "the car's rear face must change the pixels it projects to"
    # the car spans only a small patch: corners of the image and the opposite side stay untouched
    ys, xs = np.nonzero(diff)
    u_l, _ = _project(cam, np.array([17.75, -1.75 + 0.95 + 0.2, 0.0]))
    u_r, _ = _project(cam, np.array([17.75, -1.75 - 0.95 - 0.2, 0.0]))
    assert xs.min() >= u_l - 2 and xs.max() <= u_r + 2
    assert diff.sum() < 0.1 * W * H
    assert not diff[:5].any() and not diff[:, :20].any()


def test_agent_behind_camera_changes_nothing():
    cam = default_camera(W, H)
    m = _road_map()
    base = render_front_view(cam, EGO, 0.0, m, NO_AGENTS)
    behind = render_front_view(cam, EGO, 0.0, m, _agent(-12.0, -1.75))
    assert np.array_equal(base, behind)


def test_pedestrian_and_lane_boundary_visible():
    cam = default_camera(W, H)
    m = _road_map()
    base = render_front_view(cam, EGO, 0.0, m, NO_AGENTS)
    ped = render_front_view(cam, EGO, 0.0, m, _agent(12.0, 0.5, 0.6, 0.6, 1.75, "pedestrian"))
    u, v = _project(cam, np.array([11.7, 0.5, 1.0]))
    assert np.abs(ped[int(v), int(u)].astype(int) - base[int(v), int(u)].astype(int)).sum() > 30
    # the solid right road edge at y = -3.5 is drawn bright on the dark road, 8 m ahead
    u, v = _project(cam, np.array([8.0, -3.5, 0.0]))
    patch = base[int(v) - 1:int(v) + 2, int(u) - 2:int(u) + 3]
    assert patch.max() > 200


def test_near_plane_clipping_keeps_polygons_that_cross_it():
    """The road starts behind the camera: the bottom-centre pixels must be road, not background; a truck next to
    the ego that extends behind the camera is still drawn (clipped) on the left of the image."""
    cam = default_camera(W, H)
    m = _road_map()
    r = FrontRenderer(cam, m)
    img = r.render(EGO, 0.0, NO_AGENTS)
    # inside the lane, right of the centre line under the camera
    bottom = img[-3:, W // 2 + 15:W // 2 + 35].reshape(-1, 3).astype(int)
    assert np.all(np.abs(bottom - np.array([72, 70, 68])).sum(axis=1) < 10), "road polygon dropped at the near plane"
    empty = MapData()
    bg = FrontRenderer(cam, empty).render(EGO, 0.0, NO_AGENTS)
    truck = FrontRenderer(cam, empty).render(EGO, 0.0, _agent(1.0, 3.0, 12.0, 2.5, 3.0))
    diff = np.abs(truck.astype(int) - bg.astype(int)).sum(axis=2) > 0
    assert diff[:, : W // 4].mean() > 0.3  # a large, near object fills much of the left quarter
    assert not diff[:, W // 2:].any()  # and nothing on the right half


def test_render_log_camera_frames_and_size():
    n = 5
    t = 1_000_000_000 + np.arange(n, dtype=np.int64) * 100_000_000
    ag = AgentFrames(time_ns=t, frame_start=np.arange(n + 1, dtype=np.int64), track_id=np.array(["veh_000"] * n),
                     category=np.array(["vehicle"] * n),
                     state=np.tile(np.array([[15.0, -1.75, 0.8, 0.0, 4.5, 1.9, 1.6, 0.0, 0.0]]), (n, 1)))
    log = LogSegment(log_id="cam_test", dataset="test", pose_time_ns=t,
                     ego_xyz_m=np.column_stack([np.arange(n) * 1.0, np.full(n, -1.75), np.zeros(n)]),
                     ego_yaw_rad=np.zeros(n), agents=ag, map=_road_map(), command_time_ns=t,
                     command=np.ones(n, np.int8))
    out = render_log_camera(log, default_camera(160, 96), jpeg_quality=80)
    assert len(out.image_jpeg) == n and np.array_equal(out.image_time_ns, t)
    assert out.camera is not None and out.camera.width == 160
    imgs = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in out.image_jpeg]
    assert all(im.shape == (96, 160, 3) for im in imgs)
    # the ego approaches the stopped car: it grows in the image
    bg = FrontRenderer(out.camera, log.map)
    sizes = []
    for k in (0, n - 1):
        a = bg.render(np.array([k * 1.0, -1.75, 0.0]), 0.0, NO_AGENTS).astype(int)
        sizes.append((np.abs(imgs[k].astype(int) - a).sum(axis=2) > 40).sum())
    assert sizes[1] > sizes[0] > 0


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_rendering_is_frame_invariant(yaw):
    """Rotating and shifting the whole world (map, agents, ego) leaves the image unchanged."""
    cam = default_camera(W, H)
    m = _road_map()
    img0 = render_front_view(cam, EGO, 0.0, m, _agent(20.0, -1.75))
    c, s = np.cos(yaw), np.sin(yaw)
    off = np.array([300.0, -120.0])

    def tf(xy):
        return xy @ np.array([[c, s], [-s, c]]) + off

    m2 = MapData(drivable=tuple(MapPolygon(p.poly_id, tf(p.xy), p.layer) for p in m.drivable),
                 lanes=tuple(Lane(ln.lane_id, tf(ln.left_xy), tf(ln.right_xy), tf(ln.center_xy),
                                  left_mark=ln.left_mark, right_mark=ln.right_mark) for ln in m.lanes))
    tid, cat, st = _agent(20.0, -1.75)
    st = st.copy()
    st[:, :2] = tf(st[:, :2])
    st[:, 3] += yaw
    img1 = render_front_view(cam, np.array([off[0], off[1], yaw]), 0.0, m2, (tid, cat, st))
    assert np.mean(np.abs(img0.astype(int) - img1.astype(int)) > 30) < 0.005
