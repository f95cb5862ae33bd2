"""OpenScene / NAVSIM log (``navsim_logs/<split>/<log>.pkl``) -> :class:`~pipeline.types.LogSegment`.

What each field of a frame dict means (NAVSIM v1.1 ``navsim/common/dataclasses.py`` / ``dataloader.py``):

=============================  ======================================================================================
field                          use here
=============================  ======================================================================================
``token``, ``timestamp``       frame id; time in **microseconds** since the Unix epoch (-> ``*_time_ns`` x 1000)
``log_name``, ``map_location`` the log id; the nuPlan map location (``maps/<location>/<version>/map.gpkg``)
``ego2global_translation``     rear axle in the map's UTM frame (nuPlan's ego pose is the rear axle; NAVSIM's
``ego2global_rotation``        ``EgoStatus.ego_pose`` = x, y and the yaw of the ``(w, x, y, z)`` quaternion)
``ego_dynamic_state``          ego-frame vx, vy, ax, ay (kept in the sidecar; ``convert`` derives its own)
``driving_command``            one-hot ``[left, straight, right, unknown]`` -> :class:`DrivingCommand`
``anns.gt_boxes``              (N, 7) x, y, z, length, width, height, yaw of the box **centre in the ego frame**
``anns.gt_velocity_3d``        (N, 3) velocity in the ego frame
``anns.gt_names``              category (:data:`NAVSIM_CATEGORY_MAP`); ``anns.track_tokens`` stable track ids
``cams.CAM_F0``                ``data_path`` (under the sensor-blobs root), ``sensor2lidar_rotation/translation``,
                               ``cam_intrinsic``, ``distortion``; with ``lidar2ego_rotation/translation`` this gives
                               the camera's pose in the ego frame
``roadblock_ids``              the route's roadblocks (NAVSIM drops a scene whose initial frame has none)
``traffic_lights``             (lane connector id, is red) pairs
=============================  ======================================================================================

Boxes go to the map frame with the 2-D rear-axle pose of the same frame (as NAVSIM's scenario does: x, y rotated by
the ego yaw and translated, yaw + ego yaw, velocity rotated by the ego yaw); z = box z + ego z.

Rate: the LogSegment keeps NAVSIM's 2 Hz keyframes exactly (poses, agents, commands, camera frames); ``convert``
interpolates poses linearly to its 10 Hz grid and agents linearly per track, the interpolation NAVSIM's metric cache
applies to agents (``StateInterpolator``).

Camera: the raw CAM_F0 JPEG bytes are stored with the calibration (frames are undistorted and re-encoded first when
the log gives non-zero distortion, unless ``undistort=False`` keeps the raw pixels NAVSIM agents see). Cropping
(28 rows top and bottom) and resizing to the model's 512 x 256 input is the model's preprocessing, not the
importer's, so the log stays a faithful copy of the dataset.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Final

import numpy as np

from dawam_core.rotation import quat_wxyz_to_rotmat
from pipeline.sources.navsim.metric_cache import RouteGraph, plan_route
from pipeline.sources.navsim.nuplan_map import MAP_VERSION, load_nuplan_map
from pipeline.sources.navsim.pickles import load_pickle
from pipeline.types import (
    PACIFICA,
    AgentCol,
    AgentFrames,
    CameraInfo,
    DrivingCommand,
    LogSegment,
)

__all__ = ["NAVSIM_CATEGORY_MAP", "NavsimImportError", "NavsimLog", "NavsimScene", "SceneFilter",
           "import_openscene_log", "navsim_scenes", "read_openscene_frames", "read_scene_filter"]


class NavsimImportError(ValueError):
    """An OpenScene log, scene filter or sensor blob that cannot be imported; one line naming the file and field."""


# OpenScene gt_names (nuPlan tracked-object types) -> pipeline.types.OBJECT_TYPES
NAVSIM_CATEGORY_MAP: Final[Mapping[str, str]] = MappingProxyType({
    "vehicle": "vehicle",
    "bicycle": "bicycle",
    "pedestrian": "pedestrian",
    "traffic_cone": "traffic_cone",
    "barrier": "barrier",
    "czone_sign": "czone_sign",
    "generic_object": "generic_object",
})
_UNKNOWN_TYPE: Final[str] = "generic_object"
_FRONT: Final[str] = "CAM_F0"
_REQUIRED: Final[tuple[str, ...]] = ("token", "timestamp", "log_name", "map_location", "ego2global_translation",
                                     "ego2global_rotation", "driving_command", "anns")
NAVSIM_LICENSE: Final[str] = ("nuPlan / OpenScene data, CC BY-NC-SA 4.0 (non-commercial); see the NAVSIM and nuPlan "
                              "terms of use")


# --------------------------------------------------------------------------------------------------------------------
# Scene filter (NAVSIM's SceneFilter and filter_scenes)


@dataclass(frozen=True, kw_only=True)
class SceneFilter:
    """NAVSIM's ``SceneFilter``: windows of ``num_history_frames + num_future_frames`` frames every ``frame_interval``
    frames (default: the window length); a window's token is the one of its frame ``num_history_frames - 1``."""

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None
    has_route: bool = True
    max_scenes: int | None = None
    log_names: tuple[str, ...] | None = None
    tokens: tuple[str, ...] | None = None
    ignored_keys: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.num_history_frames < 1 or self.num_future_frames < 0:
            raise ValueError("scene filter: num_history_frames must be >= 1 and num_future_frames >= 0")
        if self.frame_interval is not None and self.frame_interval < 1:
            raise ValueError("scene filter: frame_interval must be >= 1")
        if self.max_scenes is not None and self.max_scenes < 1:
            raise ValueError("scene filter: max_scenes must be >= 1")

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def interval(self) -> int:
        return self.frame_interval or self.num_frames


def _yaml_scalar(text: str) -> Any:
    t = text.strip()
    if len(t) >= 2 and t[0] == t[-1] and t[0] in "'\"":
        return t[1:-1]
    low = t.lower()
    if low in ("null", "~", ""):
        return None
    if low in ("true", "false"):
        return low == "true"
    if re.fullmatch(r"[-+]?\d+", t):
        return int(t)
    return t


def _strip_comment(line: str) -> str:
    out, quote = [], ""
    for i, ch in enumerate(line):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            break
        out.append(ch)
    return "".join(out).rstrip()


_FILTER_KEYS: Final[tuple[str, ...]] = ("num_history_frames", "num_future_frames", "frame_interval", "has_route",
                                        "max_scenes", "log_names", "tokens")


def read_scene_filter(path: str | Path) -> SceneFilter:
    """A NAVSIM scene-filter YAML (``config/common/train_test_split/scene_filter/*.yaml``; the flat subset those files
    use: ``key: scalar``, ``key: [a, b]`` and block lists), or a ``.txt`` of tokens, one per line."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise NavsimImportError(f"{path}: cannot read the scene filter ({type(e).__name__}: {e})") from None
    if path.suffix == ".txt":
        toks = tuple(t.strip() for t in text.splitlines() if t.strip() and not t.strip().startswith("#"))
        return SceneFilter(tokens=toks, frame_interval=1)  # every window, so each listed token can be found
    data: dict[str, Any] = {}
    key = ""
    for n, raw in enumerate(text.splitlines(), 1):
        line = _strip_comment(raw)
        if not line.strip():
            continue
        s = line.strip()
        if s.startswith("- "):
            if not key or not isinstance(data.get(key), list):
                raise NavsimImportError(f"{path}: line {n}: list item outside a list")
            data[key].append(_yaml_scalar(s[2:]))
            continue
        if line[0].isspace() or ":" not in s:
            raise NavsimImportError(f"{path}: line {n}: unsupported YAML (only flat keys and lists): {s!r}")
        key, _, val = s.partition(":")
        key, val = key.strip(), val.strip()
        if val.startswith("["):
            if not val.endswith("]"):
                raise NavsimImportError(f"{path}: line {n}: unterminated inline list")
            inner = val[1:-1].strip()
            data[key] = [_yaml_scalar(v) for v in inner.split(",")] if inner else []
        elif val == "":
            data[key] = []
        else:
            data[key] = _yaml_scalar(val)
    kw: dict[str, Any] = {}
    for k in _FILTER_KEYS:
        if k not in data:
            continue
        v = data[k]
        if k in ("log_names", "tokens"):
            if v is not None and not isinstance(v, list):
                raise NavsimImportError(f"{path}: '{k}' must be a list or null")
            kw[k] = None if v is None or (isinstance(v, list) and not v and k == "log_names") else \
                tuple(str(x) for x in v)
        elif k == "has_route":
            if not isinstance(v, bool):
                raise NavsimImportError(f"{path}: 'has_route' must be true or false")
            kw[k] = v
        else:
            if v is not None and (not isinstance(v, int) or isinstance(v, bool)):
                raise NavsimImportError(f"{path}: '{k}' must be an integer or null")
            if v is None and k in ("num_history_frames", "num_future_frames"):
                raise NavsimImportError(f"{path}: '{k}' must be an integer")
            kw[k] = v
    ignored = tuple(sorted(k for k in data if k not in _FILTER_KEYS and not k.startswith("_")))
    try:
        return SceneFilter(**kw, ignored_keys=ignored)
    except ValueError as e:
        raise NavsimImportError(f"{path}: {e}") from None


@dataclass(frozen=True)
class NavsimScene:
    """One NAVSIM scene of a log: its token (the initial frame's), where it sits in the log, and its t0."""

    token: str
    log_name: str
    scene_token: str
    frame_idx: int  # index of the initial (t0) frame in the log
    first_frame: int
    last_frame: int
    t0_ns: int
    num_history_frames: int
    num_future_frames: int
    metric_cache: dict[str, Any] | None = None  # route_metric_cache(): what NAVSIM's metric cache derives from the map

    def to_json(self) -> dict[str, Any]:
        out = {"token": self.token, "log_name": self.log_name, "scene_token": self.scene_token,
               "frame_idx": self.frame_idx, "first_frame": self.first_frame, "last_frame": self.last_frame,
               "t0_ns": self.t0_ns, "num_history_frames": self.num_history_frames,
               "num_future_frames": self.num_future_frames}
        if self.metric_cache is not None:
            out["metric_cache"] = self.metric_cache
        return out


def route_metric_cache(graph: RouteGraph, frame: Mapping[str, Any], pose: np.ndarray) -> dict[str, Any]:
    """The scene's route as NAVSIM's metric cache derives it (:func:`~.metric_cache.plan_route`) from the initial
    frame's ``roadblock_ids`` and rear-axle pose, as a JSON-able record; ``{"error": ...}`` when it cannot be made
    (``convert`` then skips the scene and counts it)."""
    rb = [str(r) for r in (frame.get("roadblock_ids") or ())]
    try:
        plan = plan_route(graph, pose, rb)
    except ValueError as e:
        return {"error": f"frame {frame.get('token')}: route: {e}"}
    return {"route_roadblock_ids": list(plan.roadblock_ids), "route_lane_ids": list(plan.route_lane_ids),
            "start_lane_id": plan.start_lane_id, "lane_path": list(plan.lane_path),
            "speed_limit_mps": plan.speed_limit_mps,
            "unknown_roadblock_ids": [r for r in rb if r not in graph.blocks],
            "centerline": [[float(v) for v in row] for row in plan.centerline]}


def navsim_scenes(frames: Sequence[Mapping[str, Any]], flt: SceneFilter) -> list[NavsimScene]:
    """The scenes NAVSIM's ``filter_scenes`` cuts from one log (``max_scenes`` is applied per log here)."""
    want = set(flt.tokens) if flt.tokens is not None else None
    out: list[NavsimScene] = []
    for start in range(0, len(frames), flt.interval):
        window = frames[start : start + flt.num_frames]
        if len(window) < flt.num_frames:
            continue
        init = window[flt.num_history_frames - 1]
        if flt.has_route and len(init.get("roadblock_ids") or ()) == 0:
            continue
        token = str(init["token"])
        if want is not None and token not in want:
            continue
        out.append(NavsimScene(token=token, log_name=str(init["log_name"]),
                               scene_token=str(init.get("scene_token", "")),
                               frame_idx=start + flt.num_history_frames - 1, first_frame=start,
                               last_frame=start + flt.num_frames - 1, t0_ns=int(init["timestamp"]) * 1000,
                               num_history_frames=flt.num_history_frames, num_future_frames=flt.num_future_frames))
        if flt.max_scenes is not None and len(out) >= flt.max_scenes:
            break
    return out


# --------------------------------------------------------------------------------------------------------------------
# Reading and validating frames


def _arr(v: Any, shape: tuple[int, ...], where: str, dtype: Any = np.float64) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise NavsimImportError(f"{where}: not numeric ({type(e).__name__}: {e})") from None
    if a.shape != shape and not (a.size == 0 and 0 in shape):
        raise NavsimImportError(f"{where}: shape {a.shape}, expected {shape}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise NavsimImportError(f"{where}: NaN/inf value")
    return a


def read_openscene_frames(path: str | Path) -> list[dict[str, Any]]:
    """The frame dicts of one log pickle (restricted unpickling), checked: a non-empty list of dicts with the fields
    used, one ``log_name`` and ``map_location``, strictly increasing integer timestamps."""
    path = Path(path)
    frames = load_pickle(path)
    if not isinstance(frames, list) or not frames:
        raise NavsimImportError(f"{path}: expected a non-empty list of frame dicts, got {type(frames).__name__}")
    for i, f in enumerate(frames):
        if not isinstance(f, dict):
            raise NavsimImportError(f"{path}: frame {i} is a {type(f).__name__}, expected a dict")
        missing = [k for k in _REQUIRED if k not in f]
        if missing:
            raise NavsimImportError(f"{path}: frame {i} (token {f.get('token')}) has no field(s) {missing}")
        if not isinstance(f["timestamp"], (int, np.integer)) or isinstance(f["timestamp"], bool):
            raise NavsimImportError(f"{path}: frame {i} (token {f['token']}): timestamp must be integer microseconds")
    for key in ("log_name", "map_location"):
        vals = sorted({str(f[key]) for f in frames})
        if len(vals) != 1:
            raise NavsimImportError(f"{path}: frames disagree on '{key}': {vals}")
    ts = np.array([int(f["timestamp"]) for f in frames], np.int64)
    bad = np.flatnonzero(np.diff(ts) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise NavsimImportError(f"{path}: frame {i} (token {frames[i]['token']}): timestamp {ts[i]} is not after the "
                                f"previous frame's {ts[i - 1]}")
    toks = Counter(str(f["token"]) for f in frames)
    dup = sorted(t for t, c in toks.items() if c > 1)
    if dup:
        raise NavsimImportError(f"{path}: duplicate frame token(s) {dup[:5]}")
    return frames


def _yaw_of(q_wxyz: np.ndarray, where: str) -> float:
    if np.linalg.norm(q_wxyz) < 1e-9:
        raise NavsimImportError(f"{where}: zero quaternion")
    r = quat_wxyz_to_rotmat(q_wxyz[None])[0]
    return float(math.atan2(r[1, 0], r[0, 0]))


def _command(v: Any, where: str) -> int:
    a = _arr(v, (4,), where, dtype=np.float64)
    ones = np.flatnonzero(a == 1)
    if a.sum() == 0:
        return int(DrivingCommand.UNKNOWN)
    if len(ones) != 1 or np.count_nonzero(a) != 1:
        raise NavsimImportError(f"{where}: not a one-hot [left, straight, right, unknown]: {a.tolist()}")
    return int(ones[0])


def _agents(frames: Sequence[Mapping[str, Any]], path: Path, time_ns: np.ndarray, ego_xyz: np.ndarray,
            ego_yaw: np.ndarray) -> tuple[AgentFrames, Counter[str]]:
    ids, cats, states, starts = [], [], [], [0]
    unknown: Counter[str] = Counter()
    for i, f in enumerate(frames):
        where = f"{path}: frame {i} (token {f['token']}): anns"
        anns = f["anns"]
        if not isinstance(anns, dict):
            raise NavsimImportError(f"{where}: expected a dict")
        for k in ("gt_boxes", "gt_names", "gt_velocity_3d", "track_tokens"):
            if k not in anns:
                raise NavsimImportError(f"{where}: no '{k}'")
        n = len(anns["gt_names"])
        boxes = _arr(anns["gt_boxes"], (n, 7), f"{where}.gt_boxes").reshape(n, 7)
        vel = np.asarray(anns["gt_velocity_3d"], np.float64).reshape(n, -1) if n else np.zeros((0, 3))
        if vel.shape[1] < 2:
            raise NavsimImportError(f"{where}.gt_velocity_3d: shape {vel.shape}, expected (N, 3)")
        vel = vel[:, :2]
        tracks = [str(t) for t in anns["track_tokens"]]
        if len(tracks) != n:
            raise NavsimImportError(f"{where}: {len(tracks)} track_tokens for {n} gt_names")
        if len(set(tracks)) != n:
            dup = sorted(t for t, c in Counter(tracks).items() if c > 1)
            raise NavsimImportError(f"{where}: track token(s) {dup[:3]} appear twice")
        if np.any(boxes[:, 3:6] <= 0):
            j = int(np.flatnonzero(np.any(boxes[:, 3:6] <= 0, axis=1))[0])
            raise NavsimImportError(f"{where}.gt_boxes: box {j} (track {tracks[j]}) has size {boxes[j, 3:6].tolist()}")
        c, s = math.cos(ego_yaw[i]), math.sin(ego_yaw[i])
        st = np.empty((n, len(AgentCol)))
        st[:, AgentCol.CX] = ego_xyz[i, 0] + c * boxes[:, 0] - s * boxes[:, 1]
        st[:, AgentCol.CY] = ego_xyz[i, 1] + s * boxes[:, 0] + c * boxes[:, 1]
        st[:, AgentCol.CZ] = ego_xyz[i, 2] + boxes[:, 2]
        st[:, AgentCol.YAW] = np.angle(np.exp(1j * (boxes[:, 6] + ego_yaw[i])))
        st[:, AgentCol.LENGTH : AgentCol.HEIGHT + 1] = boxes[:, 3:6]
        st[:, AgentCol.VX] = c * vel[:, 0] - s * vel[:, 1]
        st[:, AgentCol.VY] = s * vel[:, 0] + c * vel[:, 1]
        names = [str(x) for x in anns["gt_names"]]
        for name in names:
            if name not in NAVSIM_CATEGORY_MAP:
                unknown[name] += 1
        order = np.argsort(np.array(tracks, dtype=str), kind="stable") if n else np.zeros(0, np.int64)
        ids += [tracks[j] for j in order]
        cats += [NAVSIM_CATEGORY_MAP.get(names[j], _UNKNOWN_TYPE) for j in order]
        states.append(st[order])
        starts.append(starts[-1] + n)
    state = np.concatenate(states, axis=0) if states else np.zeros((0, len(AgentCol)))
    return AgentFrames(time_ns=time_ns.copy(), frame_start=np.array(starts, np.int64),
                       track_id=np.array(ids, dtype=str) if ids else np.zeros(0, "<U1"),
                       category=np.array(cats, dtype=str) if cats else np.zeros(0, "<U1"), state=state), unknown


@dataclass(frozen=True)
class _FrontCamera:
    camera: CameraInfo
    time_ns: np.ndarray
    jpegs: tuple[bytes, ...]
    files: tuple[str, ...]


def _calibration(f: Mapping[str, Any], where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cam = f["cams"][_FRONT]
    for k in ("data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic"):
        if k not in cam:
            raise NavsimImportError(f"{where}: cams.{_FRONT} has no '{k}'")
    if "lidar2ego_translation" not in f or "lidar2ego_rotation" not in f:
        raise NavsimImportError(f"{where}: no lidar2ego_translation / lidar2ego_rotation (needed for the camera pose)")
    ego_from_lidar = np.eye(4)
    q = _arr(f["lidar2ego_rotation"], (4,), f"{where}: lidar2ego_rotation")
    if np.linalg.norm(q) < 1e-9:
        raise NavsimImportError(f"{where}: lidar2ego_rotation is a zero quaternion")
    ego_from_lidar[:3, :3] = quat_wxyz_to_rotmat(q[None])[0]
    ego_from_lidar[:3, 3] = _arr(f["lidar2ego_translation"], (3,), f"{where}: lidar2ego_translation")
    lidar_from_cam = np.eye(4)
    lidar_from_cam[:3, :3] = _arr(cam["sensor2lidar_rotation"], (3, 3), f"{where}: cams.{_FRONT}.sensor2lidar_rotation")
    lidar_from_cam[:3, 3] = _arr(cam["sensor2lidar_translation"], (3,),
                                 f"{where}: cams.{_FRONT}.sensor2lidar_translation")
    K = _arr(cam["cam_intrinsic"], (3, 3), f"{where}: cams.{_FRONT}.cam_intrinsic")
    dist = np.zeros(5)
    if cam.get("distortion") is not None:
        dist = np.asarray(cam["distortion"], np.float64).reshape(-1)
        if not np.all(np.isfinite(dist)):
            raise NavsimImportError(f"{where}: cams.{_FRONT}.distortion has NaN/inf")
    return ego_from_lidar @ lidar_from_cam, K, dist


def _front_camera(frames: Sequence[Mapping[str, Any]], path: Path, blobs: Path, jpeg_quality: int,
                  undistort: bool) -> _FrontCamera:
    import cv2

    cal0 = None
    jpegs, times, files = [], [], []
    size = None
    for i, f in enumerate(frames):
        where = f"{path}: frame {i} (token {f['token']})"
        if not isinstance(f.get("cams"), dict) or _FRONT not in f["cams"]:
            raise NavsimImportError(f"{where}: no cams.{_FRONT}")
        cal = _calibration(f, where)
        if cal0 is None:
            cal0 = cal
        elif not all(np.allclose(a, b, rtol=0, atol=1e-9) for a, b in zip(cal, cal0)):
            raise NavsimImportError(f"{where}: the {_FRONT} calibration changes within the log (the layout keeps one)")
        rel = str(f["cams"][_FRONT]["data_path"])
        img_path = blobs / rel
        if Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise NavsimImportError(f"{where}: cams.{_FRONT}.data_path {rel!r} must be relative, inside the blobs")
        try:
            data = img_path.read_bytes()
        except OSError as e:
            raise NavsimImportError(f"{img_path}: {_FRONT} image of frame {i} (token {f['token']}) cannot be read "
                                    f"({type(e).__name__}: {e.strerror or e})") from None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise NavsimImportError(f"{img_path}: {_FRONT} image does not decode as JPEG")
        if size is None:
            size = img.shape[:2]
        elif img.shape[:2] != size:
            raise NavsimImportError(f"{img_path}: image is {img.shape[1]}x{img.shape[0]}, earlier frames "
                                    f"{size[1]}x{size[0]}")
        if undistort and np.any(cal0[2] != 0):
            img = cv2.undistort(img, cal0[1], cal0[2])
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            if not ok:
                raise NavsimImportError(f"{img_path}: JPEG re-encode failed")
            data = buf.tobytes()
        t_us = f["cams"][_FRONT].get("timestamp", f["timestamp"])
        jpegs.append(data)
        times.append(int(t_us) * 1000)
        files.append(str(img_path))
    assert cal0 is not None and size is not None
    t = np.array(times, np.int64)
    if np.any(np.diff(t) <= 0):
        raise NavsimImportError(f"{path}: {_FRONT} timestamps are not strictly increasing")
    cam = CameraInfo(width=int(size[1]), height=int(size[0]), K=cal0[1].copy(), ego_from_cam=cal0[0].copy(),
                     frame_id="cam_front")
    return _FrontCamera(cam, t, tuple(jpegs), tuple(files))


def front_camera_files(frames: Sequence[Mapping[str, Any]], blobs: Path) -> list[Path]:
    """The CAM_F0 files a log refers to (for keying a stage unit); frames without one are skipped."""
    out = []
    for f in frames:
        cam = f.get("cams", {}).get(_FRONT) if isinstance(f.get("cams"), dict) else None
        if isinstance(cam, dict) and "data_path" in cam:
            out.append(Path(blobs) / str(cam["data_path"]))
    return out


# --------------------------------------------------------------------------------------------------------------------
# Entry point


@dataclass(frozen=True)
class NavsimLog:
    """An imported log: the LogSegment, its NAVSIM scenes, and what the layout has no slot for (per frame)."""

    log: LogSegment
    scenes: tuple[NavsimScene, ...]
    map_version: str
    map_file: str
    frames: tuple[dict[str, Any], ...] = ()
    unknown_categories: dict[str, int] = field(default_factory=dict)
    image_files: tuple[str, ...] = ()

    def sidecar(self) -> dict[str, Any]:
        """JSON-able record: scenes (tokens, t0s) and the per-frame route, traffic lights and ego dynamic state that
        the next steps (route correction, red-light connectors, NAVSIM's ego status) need."""
        return {"log_name": self.log.log_id, "map_location": self.log.map_name, "map_version": self.map_version,
                "scenes": [s.to_json() for s in self.scenes], "frames": list(self.frames),
                "unknown_categories": dict(sorted(self.unknown_categories.items()))}


def _frame_record(f: Mapping[str, Any]) -> dict[str, Any]:
    tl = []
    for item in f.get("traffic_lights") or ():
        try:
            lc, red = item
            tl.append([str(lc), bool(red)])
        except (TypeError, ValueError):
            raise NavsimImportError(f"frame {f['token']}: traffic_lights entry {item!r} is not (id, is_red)") from None
    eds = f.get("ego_dynamic_state")
    return {"token": str(f["token"]), "timestamp_us": int(f["timestamp"]),
            "roadblock_ids": [str(r) for r in (f.get("roadblock_ids") or ())], "traffic_lights": tl,
            "ego_dynamic_state": [float(x) for x in eds] if eds is not None else []}


def import_openscene_log(
    log_path: str | Path,
    *,
    maps_root: str | Path,
    sensor_blobs: str | Path | None = None,
    scene_filter: SceneFilter | None = None,
    tokens: Sequence[str] = (),
    map_margin_m: float = 120.0,
    map_version: str = MAP_VERSION,
    jpeg_quality: int = 95,
    undistort: bool = True,
) -> NavsimLog:
    """Import one OpenScene log pickle.

    Args:
        log_path: ``navsim_logs/<split>/<log>.pkl``.
        maps_root: the nuPlan maps root (``$NUPLAN_MAPS_ROOT``).
        sensor_blobs: ``sensor_blobs/<split>`` (the root the frames' ``data_path`` are relative to); None: no camera.
        scene_filter: which NAVSIM scenes to list (default: NAVSIM's default filter, every window of 4 + 10 frames).
        tokens: scene tokens that must be in this log (each missing one is an error).
        map_margin_m: map objects within this distance of the ego path's bounding box are kept.
        jpeg_quality: JPEG quality of frames re-encoded after undistortion.
        undistort: with non-zero CAM_F0 distortion, undistort the frames (the layout's frames are rectified); False
            keeps the raw bytes (the pixels NAVSIM agents see) and records the pinhole K only.

    Raises:
        NavsimImportError, PickleLoadError, NuPlanMapError, GpkgError: one line naming the file and field.
    """
    log_path = Path(log_path)
    frames = read_openscene_frames(log_path)
    by_token = {str(f["token"]): i for i, f in enumerate(frames)}
    missing = [t for t in tokens if t not in by_token]
    if missing:
        raise NavsimImportError(f"{log_path}: token(s) {missing[:5]} not in this log "
                                f"({len(missing)} missing; the log has {len(frames)} frames)")
    n = len(frames)
    time_ns = np.array([int(f["timestamp"]) * 1000 for f in frames], np.int64)
    ego_xyz = np.stack([_arr(f["ego2global_translation"], (3,), f"{log_path}: frame {i}: ego2global_translation")
                        for i, f in enumerate(frames)])
    ego_yaw = np.array([_yaw_of(_arr(f["ego2global_rotation"], (4,), f"{log_path}: frame {i}: ego2global_rotation"),
                                f"{log_path}: frame {i}: ego2global_rotation") for i, f in enumerate(frames)])
    command = np.array([_command(f["driving_command"], f"{log_path}: frame {i}: driving_command")
                        for i, f in enumerate(frames)], np.int8)
    agents, unknown = _agents(frames, log_path, time_ns, ego_xyz, ego_yaw)

    location = str(frames[0]["map_location"])
    nmap = load_nuplan_map(maps_root, location, map_version)
    window = (float(ego_xyz[:, 0].min() - map_margin_m), float(ego_xyz[:, 1].min() - map_margin_m),
              float(ego_xyz[:, 0].max() + map_margin_m), float(ego_xyz[:, 1].max() + map_margin_m))
    map_window = nmap.read(window)
    map_data = map_window.to_map_data()

    log_name = str(frames[0]["log_name"])
    flt = scene_filter or SceneFilter()
    graph = RouteGraph(map_window)  # per-log map work, shared by the log's scenes
    scenes = tuple(dataclasses.replace(s, metric_cache=route_metric_cache(
        graph, frames[s.frame_idx], np.array([ego_xyz[s.frame_idx, 0], ego_xyz[s.frame_idx, 1],
                                                   ego_yaw[s.frame_idx]])))
        for s in navsim_scenes(frames, flt))
    log = LogSegment(
        log_id=log_name, dataset="navsim", pose_time_ns=time_ns, ego_xyz_m=ego_xyz, ego_yaw_rad=ego_yaw,
        agents=agents, map=map_data, command_time_ns=time_ns.copy(), command=command, command_source="route",
        ego=PACIFICA, map_name=location, base_link_origin="rear_axle", time_epoch="unix", license=NAVSIM_LICENSE,
        source=(f"NAVSIM/OpenScene log {log_name} ({log_path.name}, {n} frames at 2 Hz), nuPlan map {location} "
                f"{nmap.version} ({nmap.crs})"),
    )
    image_files: tuple[str, ...] = ()
    if sensor_blobs is not None:
        cam = _front_camera(frames, log_path, Path(sensor_blobs), jpeg_quality, undistort)
        log = log.replace(camera=cam.camera, image_time_ns=cam.time_ns, image_jpeg=cam.jpegs,
                          source=log.source + f"; {len(cam.jpegs)} {_FRONT} frames")
        image_files = cam.files
    return NavsimLog(log=log, scenes=scenes, map_version=nmap.version, map_file=str(nmap.path),
                     frames=tuple(_frame_record(f) for f in frames), unknown_categories=dict(unknown),
                     image_files=image_files)
