"""Pinhole front-camera renderer (OpenCV rasterisation): road, lane markings, crosswalks, sky, boxes for agents.

Used by ``synth`` and by importers whose logs have no images. The world is drawn as the camera of
:class:`pipeline.types.CameraInfo` sees it: map polygons lie on the ground plane at the ego's height (maps are 2-D),
agents are boxes at their own centre height. Occlusion uses the painter's algorithm: the ground layers first, then
boxes sorted far to near, each drawing only its camera-facing faces. Every polygon that crosses the near plane (or a
wide guard band around the view) is clipped in 3-D before projection, so nothing is dropped or folded.

Static map geometry is prepared once per (camera, map) in :class:`FrontRenderer`; a frame only culls by distance,
transforms, clips what needs it and fills.
"""

from __future__ import annotations

import zlib
from collections import OrderedDict

import cv2
import numpy as np

from pipeline.types import AgentCol, CameraInfo, LogSegment, MapData

NEAR_M = 0.5
FAR_M = 80.0  # objects and map polygons beyond this distance from the camera are not drawn
GUARD = 4.0  # guard band (multiples of the half field of view) polygons are clipped to
DASH_M, GAP_M = 3.0, 6.0
MARK_Z_M = 0.01

# BGR colours
ROAD_BGR = (72, 70, 68)
JUNCTION_BGR = (78, 76, 74)
CROSSWALK_BGR = (215, 215, 215)
WHITE_BGR = (235, 235, 235)
YELLOW_BGR = (40, 200, 240)
PLAIN_LINE_BGR = (150, 150, 150)
SKY_TOP_BGR = np.array([200, 120, 60], np.float64)
SKY_HORIZON_BGR = np.array([240, 215, 190], np.float64)
GROUND_HORIZON_BGR = np.array([120, 140, 130], np.float64)
GROUND_NEAR_BGR = np.array([70, 105, 85], np.float64)
VEHICLE_PALETTE = ((40, 40, 170), (170, 170, 170), (30, 30, 30), (200, 200, 200), (150, 60, 20), (40, 110, 40),
                   (30, 150, 200), (110, 110, 120), (90, 30, 100), (230, 230, 230))
PED_PALETTE = ((40, 40, 220), (200, 90, 30), (40, 180, 230), (160, 40, 160), (60, 160, 60))
CATEGORY_BGR = {"bicycle": (200, 120, 30), "traffic_cone": (0, 110, 255), "barrier": (60, 170, 240),
                "czone_sign": (0, 150, 255), "generic_object": (120, 120, 120)}
LIGHT_DIR = np.array([0.35, 0.55, 0.76])  # world-frame light for face shading

# box corner signs (8, 3) and the 5 faces drawn (bottom is never seen from a roof camera): corner indices in order
_SIGNS = np.array([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                   [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]], np.float64)
_FACES = np.array([[4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [3, 0, 4, 7]])
_FACE_NORMALS_BOX = np.array([[0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, -1, 0], [0, 1, 0]], np.float64)


def default_camera(width: int = 512, height: int = 256, hfov_deg: float = 96.0) -> CameraInfo:
    """Pinhole front camera on the roof: 1.5 m ahead of the rear axle, 1.6 m high, looking forward, level."""
    fx = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    K = np.array([[fx, 0.0, width / 2.0], [0.0, fx, height / 2.0], [0.0, 0.0, 1.0]])
    ego_from_cam = np.eye(4)
    # optical frame: z forward (= ego x), x right (= -ego y), y down (= -ego z)
    ego_from_cam[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    ego_from_cam[:3, 3] = [1.5, 0.0, 1.6]
    return CameraInfo(width=int(width), height=int(height), K=K, ego_from_cam=ego_from_cam, frame_id="cam_front")


def _color_of(key: str, palette: tuple[tuple[int, int, int], ...]) -> np.ndarray:
    return np.array(palette[zlib.crc32(key.encode()) % len(palette)], np.float64)  # crc32: stable across runs


def _clip_polygon(poly_cam: np.ndarray, planes: np.ndarray) -> np.ndarray | None:
    """Sutherland-Hodgman clip of one convex-or-not ring (n, 3) against half-spaces ``planes @ [p, 1] >= 0``."""
    p = poly_cam
    for pl in planes:
        d = p @ pl[:3] + pl[3]
        inside = d >= 0
        if inside.all():
            continue
        if not inside.any():
            return None
        q, dq = np.roll(p, -1, axis=0), np.roll(d, -1)
        cross = inside != (dq >= 0)
        t = np.where(cross, d / np.where(cross, d - dq, 1.0), 0.0)
        inter = p + t[:, None] * (q - p)
        cand = np.stack([p, inter], axis=1).reshape(-1, 3)  # per edge: its start vertex, then the crossing point
        keep = np.stack([inside, cross], axis=1).reshape(-1)
        p = cand[keep]
        if len(p) < 3:
            return None
    return p


def _dash_segments(line_xy: np.ndarray, dashed: bool) -> np.ndarray:
    """(n, 2) polyline -> (S, 2, 2) segments: every edge, or dashes of DASH_M every DASH_M + GAP_M."""
    if len(line_xy) < 2:
        return np.zeros((0, 2, 2))
    if not dashed:
        return np.stack([line_xy[:-1], line_xy[1:]], axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line_xy, axis=0), axis=1))])
    starts = np.arange(0.0, max(s[-1] - 0.5, 0.0), DASH_M + GAP_M)
    ends = np.minimum(starts + DASH_M, s[-1])

    def at(v: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(v, s, line_xy[:, 0]), np.interp(v, s, line_xy[:, 1])], axis=1)

    return np.stack([at(starts), at(ends)], axis=1)


def _crosswalk_stripes(ring: np.ndarray, stripe_m: float = 0.6) -> list[np.ndarray]:
    """Zebra stripes (quads) for a 4-vertex crosswalk; other shapes are filled whole."""
    if len(ring) != 4:
        return [ring]
    e01, e12 = np.linalg.norm(ring[1] - ring[0]), np.linalg.norm(ring[2] - ring[1])
    if e12 > e01:  # make edge 0->1 (and 3->2) the long, across-the-road edges
        ring = np.roll(ring, -1, axis=0)
        e01 = e12
    a0, a1, b0, b1 = ring[0], ring[1], ring[3], ring[2]
    n = max(1, int(e01 / (2 * stripe_m)))
    out = []
    for k in range(n):
        t0, t1 = (2 * k + 0.5) / (2 * n), (2 * k + 1.5) / (2 * n)
        out.append(np.stack([a0 + t0 * (a1 - a0), a0 + t1 * (a1 - a0), b0 + t1 * (b1 - b0), b0 + t0 * (b1 - b0)]))
    return out


class _Ragged:
    """Polygons as concatenated (V, 2) vertices with offsets and bounding circles, for vectorised culling."""

    def __init__(self, rings: list[np.ndarray]):
        rings = [np.asarray(r, np.float64)[:, :2] for r in rings if len(r) >= 3]
        self.n = len(rings)
        self.counts = np.array([len(r) for r in rings], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        self.xy = np.concatenate(rings) if rings else np.zeros((0, 2))
        self.center = np.array([r.mean(axis=0) for r in rings]) if rings else np.zeros((0, 2))
        self.radius = np.array([np.linalg.norm(r - c, axis=1).max() for r, c in zip(rings, self.center)]) \
            if rings else np.zeros(0)


class FrontRenderer:
    """Renders frames of one camera over one map; static geometry is prepared once here."""

    def __init__(self, camera: CameraInfo, map_data: MapData):
        self.camera = camera
        self.K = np.asarray(camera.K, np.float64)
        self.ego_from_cam = np.asarray(camera.ego_from_cam, np.float64)
        self.W, self.H = int(camera.width), int(camera.height)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        gx = GUARD * max(cx, self.W - cx) / fx
        gy = GUARD * max(cy, self.H - cy) / fy
        # half-spaces in camera coordinates: z >= near, |x| <= gx z, |y| <= gy z
        self.planes = np.array([[0, 0, 1, -NEAR_M], [-1, 0, gx, 0], [1, 0, gx, 0], [0, -1, gy, 0], [0, 1, gy, 0]],
                               np.float64)
        self.background = self._background()
        road, junction = [], []
        for p in map_data.drivable:
            (junction if p.layer == "INTERSECTION" else road).append(p.xy)
        stripes = [s for c in map_data.crosswalks for s in _crosswalk_stripes(np.asarray(c.xy, np.float64))]
        self.ground_layers = [(_Ragged(road), ROAD_BGR), (_Ragged(junction), JUNCTION_BGR),
                              (_Ragged(stripes), CROSSWALK_BGR)]
        self.line_groups = self._lines(map_data)

    # --------------------------------------------------------------------------------------------- setup

    def _background(self) -> np.ndarray:
        """Sky gradient above the horizon, ground gradient below (the horizon of a level ground plane)."""
        cam_from_ego = self.ego_from_cam[:3, :3].T
        d = cam_from_ego @ np.array([1.0, 0.0, 0.0])  # a far, level, forward direction
        v_h = self.K[1, 2] + self.K[1, 1] * d[1] / max(d[2], 1e-6)
        v = np.arange(self.H, dtype=np.float64)[:, None]
        t_sky = np.clip(v / max(v_h, 1.0), 0.0, 1.0)
        sky = SKY_TOP_BGR * (1 - t_sky) + SKY_HORIZON_BGR * t_sky
        t_gnd = np.clip((v - v_h) / max(self.H - v_h, 1.0), 0.0, 1.0)
        gnd = GROUND_HORIZON_BGR * (1 - t_gnd) + GROUND_NEAR_BGR * t_gnd
        col = np.where(v < v_h, sky, gnd)
        return np.repeat(col[:, None, :], self.W, axis=1).round().astype(np.uint8)

    @staticmethod
    def _lines(map_data: MapData) -> list[tuple[np.ndarray, tuple[int, int, int]]]:
        """Lane-boundary segments grouped by colour, shared boundaries kept once."""
        seen: set[tuple[float, ...]] = set()
        groups: dict[tuple[int, int, int], list[np.ndarray]] = {}
        for lane in map_data.lanes:
            if lane.is_intersection:
                continue
            for xy, mark in ((lane.left_xy, lane.left_mark), (lane.right_xy, lane.right_mark)):
                xy = np.asarray(xy, np.float64)
                mark = (mark or "").upper()
                if len(xy) < 2 or mark in ("NONE",):
                    continue
                a, b = tuple(np.round(xy[0], 1)), tuple(np.round(xy[-1], 1))
                key = (*min(a, b), *max(a, b), len(xy))
                if key in seen:
                    continue
                seen.add(key)
                color = YELLOW_BGR if "YELLOW" in mark else (WHITE_BGR if mark else PLAIN_LINE_BGR)
                groups.setdefault(color, []).append(_dash_segments(xy, "DASH" in mark))
        return [(np.concatenate(v), k) for k, v in groups.items() if v]

    # --------------------------------------------------------------------------------------------- frame

    def _cam_from_world(self, world_from_ego_xyyaw: np.ndarray, ego_z_m: float) -> np.ndarray:
        x, y, yaw = (float(v) for v in world_from_ego_xyyaw)
        world_from_ego = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        world_from_ego[:2, :2] = [[c, -s], [s, c]]
        world_from_ego[:3, 3] = [x, y, ego_z_m]
        world_from_cam = world_from_ego @ self.ego_from_cam
        return np.linalg.inv(world_from_cam)

    def _project(self, p_cam: np.ndarray) -> np.ndarray:
        uv = p_cam[:, :2] / p_cam[:, 2:3] * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        return np.round(uv).astype(np.int32)

    def _polys_to_pixels(self, verts_cam: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
        """Ragged camera-frame rings -> pixel rings, clipping only the rings that leave the guard frustum."""
        inside = (verts_cam @ self.planes[:, :3].T + self.planes[:, 3]) >= 0  # (V, 5)
        starts = offsets[:-1]
        all_in = np.logical_and.reduceat(inside.all(axis=1), starts)
        out_any_plane = np.logical_or.reduceat(inside, starts, axis=0)  # (R, 5) some vertex inside each plane
        culled = ~out_any_plane.all(axis=1)
        uv = np.zeros((len(verts_cam), 2), np.int32)
        fast = np.repeat(all_in, np.diff(offsets))
        if fast.any():
            uv[fast] = self._project(verts_cam[fast])
        rings = []
        for r in range(len(starts)):
            a, b = offsets[r], offsets[r + 1]
            if all_in[r]:
                rings.append(uv[a:b])
            elif not culled[r]:
                clipped = _clip_polygon(verts_cam[a:b], self.planes)
                if clipped is not None:
                    rings.append(self._project(clipped))
        return rings

    def _draw_ground(self, img: np.ndarray, cam_from_world: np.ndarray, cam_xy: np.ndarray, ego_z_m: float) -> None:
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        for rag, color in self.ground_layers:
            if rag.n == 0:
                continue
            keep = np.linalg.norm(rag.center - cam_xy, axis=1) - rag.radius < FAR_M
            if not keep.any():
                continue
            sel = np.repeat(keep, rag.counts)
            xy = rag.xy[sel]
            offsets = np.concatenate([[0], np.cumsum(rag.counts[keep])])
            p = np.column_stack([xy, np.full(len(xy), ego_z_m)]) @ R.T + t
            rings = self._polys_to_pixels(p, offsets)
            if rings:
                cv2.fillPoly(img, rings, color, lineType=cv2.LINE_8)

    def _draw_lines(self, img: np.ndarray, cam_from_world: np.ndarray, cam_xy: np.ndarray, ego_z_m: float) -> None:
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        for seg, color in self.line_groups:
            mid = seg.mean(axis=1)
            keep = np.linalg.norm(mid - cam_xy, axis=1) < FAR_M
            if not keep.any():
                continue
            s = seg[keep].reshape(-1, 2)
            p = (np.column_stack([s, np.full(len(s), ego_z_m + MARK_Z_M)]) @ R.T + t).reshape(-1, 2, 3)
            z0, z1 = p[:, 0, 2], p[:, 1, 2]
            vis = (z0 > NEAR_M) | (z1 > NEAR_M)
            p, z0, z1 = p[vis], z0[vis], z1[vis]
            # move the endpoint behind the near plane onto it
            tt = np.clip((NEAR_M - z0) / np.where(np.abs(z1 - z0) > 1e-9, z1 - z0, 1e-9), 0.0, 1.0)
            q0 = np.where((z0 < NEAR_M)[:, None], p[:, 0] + tt[:, None] * (p[:, 1] - p[:, 0]), p[:, 0])
            tt1 = np.clip((NEAR_M - z1) / np.where(np.abs(z0 - z1) > 1e-9, z0 - z1, 1e-9), 0.0, 1.0)
            q1 = np.where((z1 < NEAR_M)[:, None], p[:, 1] + tt1[:, None] * (p[:, 0] - p[:, 1]), p[:, 1])
            uv0, uv1 = self._project(q0), self._project(q1)
            near = np.minimum(q0[:, 2], q1[:, 2]) < 12.0
            for mask, thick in ((~near, 1), (near, 2)):
                if mask.any():
                    cv2.polylines(img, list(np.stack([uv0[mask], uv1[mask]], axis=1)), False, color, thick,
                                  lineType=cv2.LINE_8)

    def _draw_agents(self, img: np.ndarray, cam_from_world: np.ndarray, cam_xyz: np.ndarray,
                     agents: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        track_id, category, state = agents
        if len(state) == 0:
            return
        st = np.asarray(state, np.float64)
        dist = np.linalg.norm(st[:, :2] - cam_xyz[:2], axis=1)
        keep = np.flatnonzero(dist < FAR_M + 0.5 * st[:, AgentCol.LENGTH])
        if len(keep) == 0:
            return
        st = st[keep]
        c, s = np.cos(st[:, AgentCol.YAW]), np.sin(st[:, AgentCol.YAW])
        half = 0.5 * st[:, [AgentCol.LENGTH, AgentCol.WIDTH, AgentCol.HEIGHT]]
        local = _SIGNS[None] * half[:, None, :]  # (A, 8, 3)
        world = np.empty_like(local)
        world[..., 0] = st[:, None, AgentCol.CX] + c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
        world[..., 1] = st[:, None, AgentCol.CY] + s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
        world[..., 2] = st[:, None, AgentCol.CZ] + local[..., 2]
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        cam = world @ R.T + t  # (A, 8, 3)
        in_front = (cam[..., 2] > NEAR_M).any(axis=1)
        # face normals in the world and camera-facing test
        nrm = np.empty((len(st), 5, 3))
        nrm[..., 0] = c[:, None] * _FACE_NORMALS_BOX[None, :, 0] - s[:, None] * _FACE_NORMALS_BOX[None, :, 1]
        nrm[..., 1] = s[:, None] * _FACE_NORMALS_BOX[None, :, 0] + c[:, None] * _FACE_NORMALS_BOX[None, :, 1]
        nrm[..., 2] = _FACE_NORMALS_BOX[None, :, 2]
        face_ctr = world[:, _FACES].mean(axis=2)  # (A, 5, 3)
        facing = np.sum(nrm * (face_ctr - cam_xyz), axis=-1) < 0
        shade = 0.55 + 0.45 * np.clip(nrm @ LIGHT_DIR, 0.0, 1.0)  # (A, 5)
        fog = np.clip((dist[keep] - 30.0) / (FAR_M * 1.6), 0.0, 0.6)
        order = np.argsort(-np.linalg.norm(st[:, :3] - cam_xyz, axis=1), kind="stable")
        tids, cats = np.asarray(track_id)[keep], np.asarray(category)[keep]
        for a in order:
            if not in_front[a]:
                continue
            cat = str(cats[a])
            if cat == "vehicle":
                base = _color_of(str(tids[a]), VEHICLE_PALETTE)
            elif cat == "pedestrian":
                base = _color_of(str(tids[a]), PED_PALETTE)
            else:
                base = np.array(CATEGORY_BGR.get(cat, CATEGORY_BGR["generic_object"]), np.float64)
            for f in np.flatnonzero(facing[a]):
                quad = cam[a, _FACES[f]]
                if (quad[:, 2] > NEAR_M).all() and np.all(np.abs(quad[:, 0]) <= self.planes[1, 2] * quad[:, 2]) \
                        and np.all(np.abs(quad[:, 1]) <= self.planes[3, 2] * quad[:, 2]):
                    pix = self._project(quad)
                else:
                    clipped = _clip_polygon(quad, self.planes)
                    if clipped is None:
                        continue
                    pix = self._project(clipped)
                col = base * shade[a, f] * (1 - fog[a]) + SKY_HORIZON_BGR * fog[a]
                cv2.fillConvexPoly(img, pix, tuple(int(v) for v in col), lineType=cv2.LINE_8)
                if cat == "vehicle":
                    cv2.polylines(img, [pix], True, tuple(int(v * 0.5) for v in col), 1, lineType=cv2.LINE_8)

    def render(self, world_from_ego_xyyaw: np.ndarray, ego_z_m: float,
               agents: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
        """(H, W, 3) uint8 BGR frame for the ego pose ``(x, y, yaw)`` (rear axle, map frame) at height ``ego_z_m``."""
        cam_from_world = self._cam_from_world(np.asarray(world_from_ego_xyyaw, np.float64), float(ego_z_m))
        world_from_cam = np.linalg.inv(cam_from_world)
        cam_xyz = world_from_cam[:3, 3]
        img = self.background.copy()
        self._draw_ground(img, cam_from_world, cam_xyz[:2], float(ego_z_m))
        self._draw_lines(img, cam_from_world, cam_xyz[:2], float(ego_z_m))
        self._draw_agents(img, cam_from_world, cam_xyz, agents)
        return img


_CACHE: OrderedDict[tuple[int, int], tuple[CameraInfo, MapData, FrontRenderer]] = OrderedDict()


def _renderer(camera: CameraInfo, map_data: MapData) -> FrontRenderer:
    key = (id(camera), id(map_data))
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is camera and hit[1] is map_data:
        _CACHE.move_to_end(key)
        return hit[2]
    r = FrontRenderer(camera, map_data)
    _CACHE[key] = (camera, map_data, r)  # holding the objects keeps their ids from being reused
    while len(_CACHE) > 4:
        _CACHE.popitem(last=False)
    return r


def render_front_view(camera: CameraInfo, world_from_ego_xyyaw: np.ndarray, ego_z_m: float, map: MapData,  # noqa: A002
                      agents: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """Render one (H, W, 3) uint8 BGR frame; map geometry is cached per (camera, map) object."""
    return _renderer(camera, map).render(world_from_ego_xyyaw, ego_z_m, agents)


def encode_jpeg(img_bgr: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", img_bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def render_log_camera(log: LogSegment, camera: CameraInfo | None = None, jpeg_quality: int = 90) -> LogSegment:
    """Render one JPEG per pose time (agents from the nearest annotation frame) into a copy of ``log``."""
    camera = camera or default_camera()
    renderer = FrontRenderer(camera, log.map)
    ag = log.agents
    empty = (np.zeros(0, str), np.zeros(0, str), np.zeros((0, len(AgentCol))))
    frames = []
    for k in range(len(log.pose_time_ns)):
        if ag.num_frames:
            f = int(np.clip(np.searchsorted(ag.time_ns, log.pose_time_ns[k]), 0, ag.num_frames - 1))
            if f > 0 and abs(ag.time_ns[f - 1] - log.pose_time_ns[k]) <= abs(ag.time_ns[f] - log.pose_time_ns[k]):
                f -= 1
            agents = ag.frame(f)
        else:
            agents = empty
        pose = np.array([log.ego_xyz_m[k, 0], log.ego_xyz_m[k, 1], log.ego_yaw_rad[k]])
        frames.append(encode_jpeg(renderer.render(pose, float(log.ego_xyz_m[k, 2]), agents), jpeg_quality))
    return log.replace(camera=camera, image_time_ns=np.asarray(log.pose_time_ns, np.int64).copy(),
                       image_jpeg=tuple(frames))
