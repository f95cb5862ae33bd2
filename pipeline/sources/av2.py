"""Argoverse 2 sensor-log importer: one AV2 log folder -> one in-memory :class:`~pipeline.types.LogSegment`.

Inputs per log (``docs/av2.md``, ``data_formats.md`` §2):

* ``annotations.feather``: 3-D boxes in the **egovehicle frame at each lidar sweep** (10 Hz), no velocities;
* ``city_SE3_egovehicle.feather``: ego -> city poses at every sensor timestamp (~170 Hz, irregular);
* ``map/log_map_archive_*.json``: drivable areas, lane segments, pedestrian crossings in city metres;
* optional ``sensors/cameras/ring_front_center/<timestamp_ns>.jpg`` (+ ``calibration/``).

Output frames: the LogSegment's ``map`` frame is the AV2 city frame; ``base_link`` is AV2's egovehicle frame, whose
origin is the rear-axle centre (the AV2 documentation says so, and the data agree: the origin is ~0.31 m above the
official ground-height raster, about a wheel radius, and its lateral velocity in turns is ~0.02 m/s where a box
centre 1.42 m ahead would slip at ~0.28 m/s; ``docs/av2.md``). Planning is 2-D: boxes and the ego keep yaw only, z
is kept.

Camera images: AV2's ring camera JPEGs are already rectified (the calibration's k1..k3 describe the lens and are
informational), so they are passed through byte for byte; ``undistort_images=True`` is the explicit choice for a
source whose images still need ``cv2.undistort``.

Reading Feather needs ``pyarrow`` (the optional ``av2`` extra); it is imported lazily.
"""

from __future__ import annotations

import json
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from types import MappingProxyType
from typing import Any, Final

import numpy as np

from dawam_core.rotation import quat_wxyz_to_rotmat
from pipeline.types import (
    LOG_DT_S,
    STATIC_TYPES,
    AgentCol,
    AgentFrames,
    CameraInfo,
    DrivingCommand,
    EgoSpec,
    Lane,
    LogSegment,
    MapData,
    MapPolygon,
)

__all__ = [
    "AV2_CATEGORY_MAP",
    "AV2_EGO",
    "AV2_FRONT_CAMERA",
    "AV2_LICENSE",
    "Av2CategoryWarning",
    "Av2ImportError",
    "CommandRule",
    "derive_driving_commands",
    "import_av2_log",
    "lane_centerline_xy",
    "lane_centerline_z_m",
    "resample_polyline_xy",
    "track_velocities_mps",
    "yaw_from_rotation",
]


class Av2ImportError(ValueError):
    """An AV2 log folder is missing a file or holds bad data; the message names the file and the field."""


class Av2CategoryWarning(UserWarning):
    """Annotation categories outside :data:`AV2_CATEGORY_MAP` were imported as ``generic_object``."""


# AV2 AnnotationCategories (av2-api sensor/constants.py, 30 values) -> pipeline.types.OBJECT_TYPES.
# Static (velocity forced to 0) are exactly the rows whose target is in STATIC_TYPES.
AV2_CATEGORY_MAP: Final[Mapping[str, str]] = MappingProxyType({
    # vehicles
    "REGULAR_VEHICLE": "vehicle",
    "LARGE_VEHICLE": "vehicle",
    "BUS": "vehicle",
    "BOX_TRUCK": "vehicle",
    "TRUCK": "vehicle",
    "VEHICULAR_TRAILER": "vehicle",
    "TRUCK_CAB": "vehicle",
    "SCHOOL_BUS": "vehicle",
    "ARTICULATED_BUS": "vehicle",
    "RAILED_VEHICLE": "vehicle",
    # people on foot (or pushed / rolled at walking speed)
    "PEDESTRIAN": "pedestrian",
    "STROLLER": "pedestrian",
    "WHEELCHAIR": "pedestrian",
    "OFFICIAL_SIGNALER": "pedestrian",
    # two-wheelers and small wheeled devices, with or without their riders
    "BICYCLE": "bicycle",
    "BICYCLIST": "bicycle",
    "MOTORCYCLE": "bicycle",
    "MOTORCYCLIST": "bicycle",
    "WHEELED_DEVICE": "bicycle",
    "WHEELED_RIDER": "bicycle",
    # static obstacles
    "BOLLARD": "barrier",
    "CONSTRUCTION_CONE": "traffic_cone",
    "CONSTRUCTION_BARREL": "traffic_cone",
    "SIGN": "czone_sign",
    "STOP_SIGN": "czone_sign",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": "czone_sign",
    "MESSAGE_BOARD_TRAILER": "czone_sign",
    "TRAFFIC_LIGHT_TRAILER": "czone_sign",
    # everything else
    "DOG": "generic_object",
    "ANIMAL": "generic_object",
})

# RefAV's annotations_with_ego.feather lists the ego itself; the layout never lists the ego.
_EGO_CATEGORY: Final[str] = "EGO_VEHICLE"
_UNKNOWN_TYPE: Final[str] = "generic_object"

# AV2 ego (Ford Fusion Hybrid). Estimates from public spec sheets, not from AV2 data: 4.87 x 1.85 x 1.49 m, wheel
# base 2.85 m, rear axle 1.42 m behind the box centre. RefAV's EGO_VEHICLE box is 4.877 x 2.0 x 1.473 m.
AV2_EGO: Final[EgoSpec] = EgoSpec(
    length_m=4.87, width_m=1.85, height_m=1.49, rear_axle_to_center_m=1.42, wheel_base_m=2.85
)

AV2_LICENSE: Final[str] = (
    "Argoverse 2 data (c) 2022 Argo AI, LLC; CC BY-NC-SA 4.0 https://creativecommons.org/licenses/by-nc-sa/4.0/ "
    "(non-commercial, attribution, share-alike; test fixtures only)"
)
# The attribution as the NOTICE writes it, kept verbatim in LogSegment.source.
_ATTRIBUTION: Final[str] = "\u00a9 2022 Argo AI, LLC"

_FRONT_CAMERA_NAME: Final[str] = "ring_front_center"
# AV2 publishes rectified images (k1..k3 are informational): importing them must not undistort a second time.
AV2_UNDISTORT_IMAGES: Final[bool] = False

# Camera optical frame (z forward, x right, y down) expressed in the ego frame (x forward, y left, z up).
_EGO_R_OPTICAL: Final[np.ndarray] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _default_front_camera() -> CameraInfo:
    """ring_front_center as calibrated in av2-api's copy of log 7fab2350 (portrait 1550 x 2048)."""
    ego_from_cam = np.eye(4)
    ego_from_cam[:3, :3] = _EGO_R_OPTICAL
    ego_from_cam[:3, 3] = (1.635, 0.003, 1.398)
    K = np.array([[1776.04, 0.0, 778.0], [0.0, 1776.04, 1013.5], [0.0, 0.0, 1.0]])
    return CameraInfo(width=1550, height=2048, K=K, ego_from_cam=ego_from_cam, frame_id="cam_front")


AV2_FRONT_CAMERA: Final[CameraInfo] = _default_front_camera()


class PoseField(IntEnum):
    """Columns of the stacked pose arrays read from ``city_SE3_egovehicle`` / ``annotations`` (quaternion w,x,y,z
    then translation)."""

    QW = 0
    QX = 1
    QY = 2
    QZ = 3
    TX = 4
    TY = 5
    TZ = 6


_POSE_COLUMNS: Final[tuple[str, ...]] = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
_ANNOTATION_COLUMNS: Final[tuple[str, ...]] = (
    "timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m", *_POSE_COLUMNS
)
_EGO_POSE_COLUMNS: Final[tuple[str, ...]] = ("timestamp_ns", *_POSE_COLUMNS)


@dataclass(frozen=True, kw_only=True)
class CommandRule:
    """How the driving command is derived from the expert's own future path (AV2 has no route).

    For pose ``i`` the look-ahead pose ``j`` is the later of "first pose at least ``lookahead_m`` further along the
    path" and "``lookahead_s`` later", clipped to the log end. ``wrap(yaw_j - yaw_i)`` above ``+turn_deg`` is LEFT,
    below ``-turn_deg`` RIGHT, otherwise STRAIGHT.
    """

    lookahead_m: float = 25.0
    lookahead_s: float = 3.0
    turn_deg: float = 20.0

    def __post_init__(self) -> None:
        if self.lookahead_m < 0 or self.lookahead_s < 0:
            raise ValueError("CommandRule: lookahead_m and lookahead_s must be >= 0")
        if not 0.0 < self.turn_deg < 180.0:
            raise ValueError("CommandRule: turn_deg must be in (0, 180)")


# --------------------------------------------------------------------------------------------------------------------
# Pure geometry (array in, array out)


def yaw_from_rotation(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (...,) heading of the rotated x axis about z (rad, CCW from +x)."""
    return np.arctan2(rot[..., 1, 0], rot[..., 0, 0])


def track_velocities_mps(track_code: np.ndarray, time_ns: np.ndarray, xy_m: np.ndarray) -> np.ndarray:
    """Per-track central differences of positions.

    Args:
        track_code: (A,) int track index; rows must be sorted by (track_code, time_ns).
        time_ns: (A,) int64 observation times, strictly increasing within a track.
        xy_m: (A, D) positions (any frame; the velocity is in the same frame).

    Returns:
        (A, D) velocity in m/s: central difference inside a track, one-sided at its ends, 0 for a single observation.
    """
    n = track_code.shape[0]
    idx = np.arange(n)
    same_prev = np.zeros(n, bool)
    same_next = np.zeros(n, bool)
    same_prev[1:] = track_code[1:] == track_code[:-1]
    same_next[:-1] = same_prev[1:]
    lo = np.where(same_prev, idx - 1, idx)
    hi = np.where(same_next, idx + 1, idx)
    dt_s = (time_ns[hi] - time_ns[lo]).astype(np.float64) * 1e-9
    ok = hi != lo
    vel = np.zeros_like(xy_m, dtype=np.float64)
    vel[ok] = (xy_m[hi[ok]] - xy_m[lo[ok]]) / dt_s[ok, None]
    return vel


def resample_polyline_xy(xy: np.ndarray, num: int) -> np.ndarray:
    """(n, 2) polyline -> (num, 2) points equally spaced by arc length, first and last points kept."""
    seg_m = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s_m = np.concatenate([[0.0], np.cumsum(seg_m)])
    if s_m[-1] <= 0.0:  # degenerate: every point equal
        return np.repeat(xy[:1], num, axis=0)
    target_m = np.linspace(0.0, s_m[-1], num)
    return np.stack([np.interp(target_m, s_m, xy[:, 0]), np.interp(target_m, s_m, xy[:, 1])], axis=1)


def lane_centerline_xy(left_xy: np.ndarray, right_xy: np.ndarray) -> np.ndarray:
    """Centerline as the mean of the left and right boundaries, each resampled by arc length to the larger point
    count (AV2 sensor maps carry no centerline)."""
    num = max(left_xy.shape[0], right_xy.shape[0], 2)
    return 0.5 * (resample_polyline_xy(left_xy, num) + resample_polyline_xy(right_xy, num))


def lane_centerline_z_m(left_xy: np.ndarray, left_z_m: np.ndarray, right_xy: np.ndarray,
                        right_z_m: np.ndarray) -> np.ndarray:
    """Heights of :func:`lane_centerline_xy`'s points: each boundary's z interpolated at the same arc-length
    fractions (measured in x, y, as the centerline's points are), then averaged."""
    num = max(left_xy.shape[0], right_xy.shape[0], 2)

    def resample_z(xy: np.ndarray, z: np.ndarray) -> np.ndarray:
        s_m = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        if s_m[-1] <= 0.0:
            return np.full(num, float(np.mean(z)))
        return np.interp(np.linspace(0.0, s_m[-1], num), s_m, z)

    return 0.5 * (resample_z(left_xy, left_z_m) + resample_z(right_xy, right_z_m))


def derive_driving_commands(
    time_ns: np.ndarray, xy_m: np.ndarray, yaw_rad: np.ndarray, rule: CommandRule = CommandRule()
) -> np.ndarray:
    """Driving command per pose from the heading change over the path ahead (see :class:`CommandRule`).

    Args:
        time_ns: (T,) int64 strictly increasing pose times.
        xy_m: (T, 2) rear-axle positions in the map frame.
        yaw_rad: (T,) headings in the map frame.

    Returns:
        (T,) int8 :class:`DrivingCommand` values.
    """
    t = time_ns.shape[0]
    if t == 0:
        return np.zeros(0, np.int8)
    arc_m = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy_m, axis=0), axis=1))])
    j_dist = np.searchsorted(arc_m, arc_m + rule.lookahead_m, side="left")
    j_time = np.searchsorted(time_ns, time_ns + int(round(rule.lookahead_s * 1e9)), side="left")
    j = np.minimum(np.maximum(j_dist, j_time), t - 1)
    dyaw_rad = np.angle(np.exp(1j * (yaw_rad[j] - yaw_rad)))
    thr = np.deg2rad(rule.turn_deg)
    cmd = np.full(t, DrivingCommand.STRAIGHT, np.int8)
    cmd[dyaw_rad > thr] = DrivingCommand.LEFT
    cmd[dyaw_rad < -thr] = DrivingCommand.RIGHT
    return cmd


# --------------------------------------------------------------------------------------------------------------------
# Readers


def _pyarrow_feather() -> Any:
    try:
        import pyarrow.feather as feather
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise Av2ImportError(
            "reading Argoverse 2 Feather tables needs pyarrow: pip install -e '.[av2]' in the checkout"
        ) from e
    return feather


def _read_table(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Read the named columns of a Feather table as numpy arrays, checking presence, dtype class and finiteness."""
    if not path.is_file():
        raise Av2ImportError(f"{path}: missing table")
    feather = _pyarrow_feather()
    try:
        table = feather.read_table(path)
    except Exception as e:  # pyarrow raises several types for corrupt files
        raise Av2ImportError(f"{path}: cannot read Feather table ({type(e).__name__}: {e})") from e
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise Av2ImportError(f"{path}: missing column(s) {missing} (has {table.column_names})")
    out: dict[str, np.ndarray] = {}
    for c in columns:
        col = table.column(c)
        if col.null_count:
            row = int(np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))[0])
            raise Av2ImportError(f"{path}: column '{c}' has {col.null_count} null value(s), first at row {row}")
        arr = col.to_numpy(zero_copy_only=False)
        if c == "timestamp_ns":
            if not np.issubdtype(arr.dtype, np.integer):
                raise Av2ImportError(f"{path}: column 'timestamp_ns' must be integer ns, got {arr.dtype}")
            arr = arr.astype(np.int64)
        elif c in ("track_uuid", "category"):
            arr = arr.astype(str)
        else:
            if not np.issubdtype(arr.dtype, np.number):
                raise Av2ImportError(f"{path}: column '{c}' must be numeric, got {arr.dtype}")
            arr = arr.astype(np.float64)
            bad = ~np.isfinite(arr)
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                ts = ""
                if "timestamp_ns" in out:
                    ts = f", timestamp_ns {int(out['timestamp_ns'][row])}"
                raise Av2ImportError(f"{path}: column '{c}' has {int(bad.sum())} NaN/inf value(s), first at row "
                                     f"{row}{ts}")
        out[c] = arr
    return out


def _stack_pose(cols: dict[str, np.ndarray], path: Path) -> np.ndarray:
    """(N, 7) pose array (:class:`PoseField` columns); rejects zero quaternions."""
    pose = np.stack([cols[c] for c in _POSE_COLUMNS], axis=1)
    qn = np.linalg.norm(pose[:, PoseField.QW : PoseField.QZ + 1], axis=1)
    if np.any(qn < 1e-9):
        row = int(np.flatnonzero(qn < 1e-9)[0])
        raise Av2ImportError(f"{path}: zero quaternion (qw, qx, qy, qz) at row {row}, timestamp_ns "
                             f"{int(cols['timestamp_ns'][row])}")
    return pose


def _read_ego_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Return (time_ns (P,) sorted, pose (P, 7)) of city_SE3_egovehicle."""
    cols = _read_table(path, _EGO_POSE_COLUMNS)
    if cols["timestamp_ns"].shape[0] == 0:
        raise Av2ImportError(f"{path}: table is empty")
    pose = _stack_pose(cols, path)
    order = np.argsort(cols["timestamp_ns"], kind="stable")
    time_ns = cols["timestamp_ns"][order]
    dup = np.flatnonzero(np.diff(time_ns) == 0)
    if dup.size:
        raise Av2ImportError(f"{path}: duplicate timestamp_ns {int(time_ns[dup[0]])}")
    return time_ns, pose[order]


def _lookup_exact(table_time_ns: np.ndarray, query_ns: np.ndarray, path: Path, what: str) -> np.ndarray:
    """Row of each query time in a sorted time table; every query must match exactly."""
    idx = np.clip(np.searchsorted(table_time_ns, query_ns), 0, table_time_ns.shape[0] - 1)
    miss = table_time_ns[idx] != query_ns
    if miss.any():
        raise Av2ImportError(f"{path}: no ego pose at {what} timestamp_ns {int(query_ns[np.flatnonzero(miss)[0]])} "
                             f"({int(miss.sum())} {what} timestamp(s) without an exact pose)")
    return idx


def _fill_sweep_gaps(sweep_ns: np.ndarray, pose_ns: np.ndarray) -> np.ndarray:
    """Pose times at ~10 Hz: the sweep times, plus the pose-table times nearest a 10 Hz grid inside any gap between
    sweeps longer than 1.5 frames (a sweep without annotations leaves no timestamp)."""
    step_ns = int(LOG_DT_S * 1e9)
    gaps = np.flatnonzero(np.diff(sweep_ns) > 1.5 * step_ns)
    if gaps.size == 0:
        return sweep_ns
    extra = []
    for g in gaps:  # rare; one small vector op per gap
        a, b = int(sweep_ns[g]), int(sweep_ns[g + 1])
        n = int(round((b - a) / step_ns)) - 1
        grid = a + (np.arange(1, n + 1) * (b - a)) // (n + 1)
        near = np.clip(np.searchsorted(pose_ns, grid), 1, pose_ns.shape[0] - 1)
        near -= (grid - pose_ns[near - 1]) < (pose_ns[near] - grid)
        extra.append(pose_ns[near])
    out = np.unique(np.concatenate([sweep_ns, *extra]))
    return out


def _map_categories(category: np.ndarray, path: Path) -> np.ndarray:
    """AV2 category strings -> object types; warn once with the count of unknown ones."""
    uniq, inv = np.unique(category, return_inverse=True)
    mapped = np.array([AV2_CATEGORY_MAP.get(c, _UNKNOWN_TYPE) for c in uniq], dtype=object)
    unknown = [c for c in uniq if c not in AV2_CATEGORY_MAP]
    if unknown:
        n_rows = int(np.isin(category, unknown).sum())
        warnings.warn(f"{path}: {n_rows} annotation row(s) with unknown categories {unknown} imported as "
                      f"{_UNKNOWN_TYPE}", Av2CategoryWarning, stacklevel=3)
    return mapped[inv].astype(str)


def _read_agents(path: Path, pose_time_ns: np.ndarray, pose: np.ndarray, pose_path: Path) -> AgentFrames:
    """Boxes from the ego frame at each sweep to the city frame; velocities by per-track central differences."""
    cols = _read_table(path, _ANNOTATION_COLUMNS)
    keep = cols["category"] != _EGO_CATEGORY
    cols = {k: v[keep] for k, v in cols.items()}
    n = cols["timestamp_ns"].shape[0]
    if n == 0:
        raise Av2ImportError(f"{path}: no annotation rows")
    size = np.stack([cols["length_m"], cols["width_m"], cols["height_m"]], axis=1)
    bad = np.flatnonzero(np.any(size <= 0.0, axis=1))
    if bad.size:
        r = int(bad[0])
        raise Av2ImportError(f"{path}: non-positive box size (length_m, width_m, height_m) {size[r].tolist()} for "
                             f"track_uuid {cols['track_uuid'][r]} at timestamp_ns {int(cols['timestamp_ns'][r])}")
    box = _stack_pose(cols, path)

    row = _lookup_exact(pose_time_ns, cols["timestamp_ns"], pose_path, "annotation")
    city_r_ego = quat_wxyz_to_rotmat(pose[row, PoseField.QW : PoseField.QZ + 1])
    ego_r_box = quat_wxyz_to_rotmat(box[:, PoseField.QW : PoseField.QZ + 1])
    center_city = np.einsum("nij,nj->ni", city_r_ego, box[:, PoseField.TX :]) + pose[row, PoseField.TX :]
    yaw_city = yaw_from_rotation(city_r_ego @ ego_r_box)

    # Sort by (track, time) for differencing; tracks must not repeat within a sweep.
    track_u, track_code = np.unique(cols["track_uuid"], return_inverse=True)
    order = np.lexsort((cols["timestamp_ns"], track_code))
    tc, ts = track_code[order], cols["timestamp_ns"][order]
    dup = np.flatnonzero((tc[1:] == tc[:-1]) & (ts[1:] == ts[:-1]))
    if dup.size:
        r = order[dup[0]]
        raise Av2ImportError(f"{path}: track_uuid {cols['track_uuid'][r]} appears twice at timestamp_ns "
                             f"{int(cols['timestamp_ns'][r])}")
    vel_xy = np.empty((n, 2))
    vel_xy[order] = track_velocities_mps(tc, ts, center_city[order, :2])

    obj_type = _map_categories(cols["category"], path)
    vel_xy[np.isin(obj_type, STATIC_TYPES)] = 0.0

    state = np.empty((n, len(AgentCol)))
    state[:, AgentCol.CX : AgentCol.CZ + 1] = center_city
    state[:, AgentCol.YAW] = yaw_city
    state[:, AgentCol.LENGTH : AgentCol.HEIGHT + 1] = size
    state[:, AgentCol.VX : AgentCol.VY + 1] = vel_xy

    # Frame-major layout, deterministic row order (time, track id).
    fo = np.lexsort((track_code, cols["timestamp_ns"]))
    time_sorted = cols["timestamp_ns"][fo]
    frame_time, frame_first = np.unique(time_sorted, return_index=True)
    frame_start = np.concatenate([frame_first, [n]]).astype(np.int64)
    return AgentFrames(
        time_ns=frame_time.astype(np.int64),
        frame_start=frame_start,
        track_id=track_u[track_code[fo]].astype(str),
        category=obj_type[fo],
        state=state[fo],
    )


def _xyz_list(points: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
    """JSON list of {x, y[, z]} -> (n, 2) x, y and (n,) z (empty when no point has a z), validated finite; a z on
    some points only is an error (heights of one record come from one survey)."""
    if not isinstance(points, list):
        raise Av2ImportError(f"{where}: expected a list of points, got {type(points).__name__}")
    try:
        xy = np.array([[p["x"], p["y"]] for p in points], dtype=np.float64).reshape(-1, 2)
        has_z = [isinstance(p, dict) and "z" in p for p in points]
        z = np.array([p["z"] for p in points], dtype=np.float64) if points and all(has_z) else np.zeros(0)
    except (KeyError, TypeError, ValueError) as e:
        raise Av2ImportError(f"{where}: bad point ({type(e).__name__}: {e})") from e
    if not np.all(np.isfinite(xy)):
        raise Av2ImportError(f"{where}: NaN/inf coordinate")
    if any(has_z) and not all(has_z):
        raise Av2ImportError(f"{where}: {sum(has_z)} of {len(points)} points have a z (all or none)")
    if not np.all(np.isfinite(z)):
        raise Av2ImportError(f"{where}: NaN/inf z at point {int(np.flatnonzero(~np.isfinite(z))[0])}")
    return xy, z


def _open_ring(xy: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop a repeated closing vertex (same x, y), from both x, y and z."""
    if xy.shape[0] > 1 and np.array_equal(xy[0], xy[-1]):
        return xy[:-1], z[:-1] if len(z) else z
    return xy, z


def _opt_id(v: Any) -> str:
    return "" if v is None else str(v)


def _find_map_file(log_dir: Path) -> Path:
    files = sorted((log_dir / "map").glob("log_map_archive_*.json"))
    if len(files) != 1:
        raise Av2ImportError(f"{log_dir / 'map'}: expected exactly one log_map_archive_*.json, found "
                             f"{[f.name for f in files]}")
    return files[0]


def _map_name(path: Path) -> str:
    """``log_map_archive_<log>____PIT_city_47896.json`` -> ``PIT_city_47896``."""
    m = re.match(r"log_map_archive_.*?_{4}(.+)\.json$", path.name)
    return m.group(1) if m else ""


def _read_map(path: Path) -> MapData:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise Av2ImportError(f"{path}: cannot read map JSON ({type(e).__name__}: {e})") from e
    for key in ("drivable_areas", "lane_segments", "pedestrian_crossings"):
        if not isinstance(data.get(key), dict):
            raise Av2ImportError(f"{path}: missing dict '{key}'")

    drivable = []
    for key in sorted(data["drivable_areas"], key=str):
        rec = data["drivable_areas"][key]
        where = f"{path}: drivable_areas[{key}].area_boundary"
        xy, z = _open_ring(*_xyz_list(rec.get("area_boundary"), where))
        if xy.shape[0] < 3:
            raise Av2ImportError(f"{where}: polygon has {xy.shape[0]} < 3 vertices")
        drivable.append(MapPolygon(poly_id=str(rec.get("id", key)), xy=xy, layer="ROADBLOCK", z_m=z))

    lanes = []
    for key in sorted(data["lane_segments"], key=str):
        rec = data["lane_segments"][key]
        where = f"{path}: lane_segments[{key}]"
        left, left_z = _xyz_list(rec.get("left_lane_boundary"), f"{where}.left_lane_boundary")
        right, right_z = _xyz_list(rec.get("right_lane_boundary"), f"{where}.right_lane_boundary")
        for name, b in (("left_lane_boundary", left), ("right_lane_boundary", right)):
            if b.shape[0] < 2:
                raise Av2ImportError(f"{where}.{name}: polyline has {b.shape[0]} < 2 points")
        if bool(len(left_z)) != bool(len(right_z)):
            raise Av2ImportError(f"{where}: one lane boundary has heights (z) and the other not")
        with_z = bool(len(left_z))
        lanes.append(Lane(
            lane_id=str(rec.get("id", key)),
            left_xy=left,
            right_xy=right,
            center_xy=lane_centerline_xy(left, right),
            is_intersection=bool(rec.get("is_intersection", False)),
            predecessors=tuple(str(p) for p in rec.get("predecessors") or ()),
            successors=tuple(str(s) for s in rec.get("successors") or ()),
            left_neighbor=_opt_id(rec.get("left_neighbor_id")),
            right_neighbor=_opt_id(rec.get("right_neighbor_id")),
            lane_type=str(rec.get("lane_type") or "VEHICLE"),
            left_mark=str(rec.get("left_lane_mark_type") or ""),
            right_mark=str(rec.get("right_lane_mark_type") or ""),
            left_z_m=left_z, right_z_m=right_z,
            center_z_m=lane_centerline_z_m(left, left_z, right, right_z) if with_z else np.zeros(0),
        ))

    crosswalks = []
    for key in sorted(data["pedestrian_crossings"], key=str):
        rec = data["pedestrian_crossings"][key]
        where = f"{path}: pedestrian_crossings[{key}]"
        e1, z1 = _xyz_list(rec.get("edge1"), f"{where}.edge1")
        e2, z2 = _xyz_list(rec.get("edge2"), f"{where}.edge2")
        if bool(len(z1)) != bool(len(z2)):
            raise Av2ImportError(f"{where}: one edge has heights (z) and the other not")
        xy, z = _open_ring(np.concatenate([e1, e2[::-1]], axis=0), np.concatenate([z1, z2[::-1]]))
        if xy.shape[0] < 3:
            raise Av2ImportError(f"{where}: crossing has {xy.shape[0]} < 3 vertices")
        crosswalks.append(MapPolygon(poly_id=str(rec.get("id", key)), xy=xy, layer="CROSSWALK", z_m=z))
    return MapData(drivable=tuple(drivable), lanes=tuple(lanes), crosswalks=tuple(crosswalks))


def _read_front_calibration(log_dir: Path, width: int, height: int) -> tuple[CameraInfo, np.ndarray | None]:
    """Calibration of ring_front_center from ``calibration/`` if present, else :data:`AV2_FRONT_CAMERA` scaled to the
    image size. Returns (camera, distortion (5,) OpenCV coefficients or None)."""
    intr_path = log_dir / "calibration" / "intrinsics.feather"
    extr_path = log_dir / "calibration" / "egovehicle_SE3_sensor.feather"
    if not (intr_path.is_file() and extr_path.is_file()):
        d = AV2_FRONT_CAMERA
        K = d.K.copy()
        K[0] *= width / d.width
        K[1] *= height / d.height
        return CameraInfo(width=width, height=height, K=K, ego_from_cam=d.ego_from_cam.copy()), None
    feather = _pyarrow_feather()

    def row_of(path: Path, cols: tuple[str, ...]) -> dict[str, Any]:
        try:
            table = feather.read_table(path)
        except Exception as e:
            raise Av2ImportError(f"{path}: cannot read Feather table ({type(e).__name__}: {e})") from e
        missing = [c for c in ("sensor_name", *cols) if c not in table.column_names]
        if missing:
            raise Av2ImportError(f"{path}: missing column(s) {missing}")
        names = table.column("sensor_name").to_pylist()
        if _FRONT_CAMERA_NAME not in names:
            raise Av2ImportError(f"{path}: no row with sensor_name '{_FRONT_CAMERA_NAME}'")
        r = names.index(_FRONT_CAMERA_NAME)
        vals = {c: table.column(c)[r].as_py() for c in cols}
        for c, v in vals.items():
            if v is None or not np.isfinite(float(v)):
                raise Av2ImportError(f"{path}: column '{c}' of '{_FRONT_CAMERA_NAME}' is {v}")
        return vals

    intr = row_of(intr_path, ("fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "k3", "width_px", "height_px"))
    extr = row_of(extr_path, _POSE_COLUMNS)
    if (int(intr["width_px"]), int(intr["height_px"])) != (width, height):
        raise Av2ImportError(f"{intr_path}: '{_FRONT_CAMERA_NAME}' is {intr['width_px']}x{intr['height_px']} but its "
                             f"images are {width}x{height}")
    K = np.array([[intr["fx_px"], 0.0, intr["cx_px"]], [0.0, intr["fy_px"], intr["cy_px"]], [0.0, 0.0, 1.0]])
    ego_from_cam = np.eye(4)
    ego_from_cam[:3, :3] = quat_wxyz_to_rotmat(np.array([[extr[c] for c in _POSE_COLUMNS[:4]]]))[0]
    ego_from_cam[:3, 3] = [extr["tx_m"], extr["ty_m"], extr["tz_m"]]
    dist = np.array([intr["k1"], intr["k2"], 0.0, 0.0, intr["k3"]], dtype=np.float64)
    cam = CameraInfo(width=width, height=height, K=K, ego_from_cam=ego_from_cam)
    return cam, (dist if np.any(dist != 0.0) else None)


def _read_front_images(
    log_dir: Path, pose_time_ns: np.ndarray, camera: CameraInfo | None, jpeg_quality: int,
    undistort_images: bool = False,
) -> tuple[CameraInfo, np.ndarray, tuple[bytes, ...]] | None:
    """The ring_front_center JPEG nearest each pose (within half a frame). The original bytes are kept (AV2 images
    are rectified); only with ``undistort_images`` and a calibration with distortion are they undistorted and
    re-encoded. None when the log has no front images."""
    img_dir = log_dir / "sensors" / "cameras" / _FRONT_CAMERA_NAME
    files = sorted(img_dir.glob("*.jpg")) if img_dir.is_dir() else []
    if not files:
        return None
    import cv2

    try:
        img_ns = np.array([int(f.stem) for f in files], dtype=np.int64)
    except ValueError as e:
        raise Av2ImportError(f"{img_dir}: image names must be <timestamp_ns>.jpg ({e})") from e
    order = np.argsort(img_ns)
    img_ns, files = img_ns[order], [files[i] for i in order]
    # Nearest image per pose, kept if within half a 10 Hz frame; one image at most per pose.
    near = np.clip(np.searchsorted(img_ns, pose_time_ns), 1, max(img_ns.shape[0] - 1, 1))
    if img_ns.shape[0] > 1:
        near -= (pose_time_ns - img_ns[near - 1]) < (img_ns[near] - pose_time_ns)
    else:
        near[:] = 0
    ok = np.abs(img_ns[near] - pose_time_ns) <= int(0.5 * LOG_DT_S * 1e9)
    pick = np.unique(near[ok])
    if pick.size == 0:
        return None

    first = cv2.imread(str(files[pick[0]]), cv2.IMREAD_COLOR)
    if first is None:
        raise Av2ImportError(f"{files[pick[0]]}: image does not decode")
    h, w = first.shape[:2]
    dist = None
    if camera is None:
        camera, dist = _read_front_calibration(log_dir, w, h)
    elif (camera.width, camera.height) != (w, h):
        raise Av2ImportError(f"{files[pick[0]]}: image is {w}x{h} but the given camera is "
                             f"{camera.width}x{camera.height}")
    jpegs = []
    for i in pick:  # decode only to validate / undistort; otherwise keep the original bytes
        data = files[i].read_bytes()
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.shape[:2] != (h, w):
            raise Av2ImportError(f"{files[i]}: image does not decode to {w}x{h}")
        if undistort_images and dist is not None:
            img = cv2.undistort(img, camera.K, dist)
            ok_enc, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            if not ok_enc:
                raise Av2ImportError(f"{files[i]}: JPEG re-encode failed")
            data = buf.tobytes()
        jpegs.append(data)
    return camera, img_ns[pick], tuple(jpegs)


# --------------------------------------------------------------------------------------------------------------------
# Entry point


def import_av2_log(
    log_dir: Path,
    *,
    render_camera: bool = True,
    camera: CameraInfo | None = None,
    command_rule: CommandRule = CommandRule(),
    jpeg_quality: int = 90,
    undistort_images: bool = AV2_UNDISTORT_IMAGES,
) -> LogSegment:
    """Convert one Argoverse 2 sensor-log folder into a :class:`LogSegment`.

    Args:
        log_dir: the log folder (``annotations.feather``, ``city_SE3_egovehicle.feather``, ``map/``).
        render_camera: when the log has no ring_front_center images, render the front view from the log's geometry
            (``pipeline.render.camera.render_log_camera``); when False such a log gets no camera.
        camera: the camera to render with (renderer default if None); for a log with images, overrides the
            calibration read from ``calibration/`` (images must match its size, and are used as they are).
        command_rule: how the driving command is derived from the expert path.
        jpeg_quality: JPEG quality for rendered or undistorted frames.
        undistort_images: undistort the camera images with the calibration's k1, k2, k3 (default False: AV2 images
            are already rectified and a second undistortion bends straight lines; True only for a source whose
            images are raw).

    Returns:
        The log: poses at the annotation sweeps (10 Hz) in the city frame, agents, map, derived commands, camera.

    Raises:
        Av2ImportError: a missing/unreadable file, a missing column, NaN values, a sweep without an exact pose, ...
    """
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise Av2ImportError(f"{log_dir}: not a directory")
    pose_path = log_dir / "city_SE3_egovehicle.feather"
    ann_path = log_dir / "annotations.feather"
    map_path = _find_map_file(log_dir)

    table_ns, table_pose = _read_ego_poses(pose_path)
    agents = _read_agents(ann_path, table_ns, table_pose, pose_path)

    # Ego poses at the 10 Hz sweep times (the pose table is ~170 Hz, and every sweep time is in it exactly).
    pose_time_ns = _fill_sweep_gaps(agents.time_ns, table_ns)
    rows = _lookup_exact(table_ns, pose_time_ns, pose_path, "sweep")
    ego_pose = table_pose[rows]
    ego_xyz_m = ego_pose[:, PoseField.TX :].copy()
    ego_yaw_rad = yaw_from_rotation(quat_wxyz_to_rotmat(ego_pose[:, PoseField.QW : PoseField.QZ + 1]))
    command = derive_driving_commands(pose_time_ns, ego_xyz_m[:, :2], ego_yaw_rad, command_rule)

    log = LogSegment(
        log_id=log_dir.name,
        dataset="av2",
        pose_time_ns=pose_time_ns,
        ego_xyz_m=ego_xyz_m,
        ego_yaw_rad=ego_yaw_rad,
        agents=agents,
        map=_read_map(map_path),
        command_time_ns=pose_time_ns.copy(),
        command=command,
        command_source="derived",
        ego=AV2_EGO,
        map_name=_map_name(map_path),
        base_link_origin="rear_axle",
        time_epoch="av2",
        license=AV2_LICENSE,
        source=(f"Argoverse 2 sensor log {log_dir.name}, {_ATTRIBUTION}, CC BY-NC-SA 4.0; files "
                f"{ann_path.name}, {pose_path.name}, map/{map_path.name}; commands derived "
                f"(lookahead {command_rule.lookahead_m:g} m / {command_rule.lookahead_s:g} s, "
                f"+-{command_rule.turn_deg:g} deg)"),
    )

    images = _read_front_images(log_dir, pose_time_ns, camera, jpeg_quality, undistort_images)
    if images is not None:
        cam, img_ns, jpegs = images
        return log.replace(camera=cam, image_time_ns=img_ns, image_jpeg=jpegs,
                           source=log.source + f"; {len(jpegs)} {_FRONT_CAMERA_NAME} images")
    if not render_camera:
        return log
    try:
        from pipeline.render.camera import render_log_camera
    except ImportError as e:
        raise Av2ImportError(f"{log_dir}: the log has no front-camera images and the renderer "
                             f"(pipeline.render.camera) is unavailable ({e}); pass render_camera=False") from e
    rendered = render_log_camera(log, camera, jpeg_quality=jpeg_quality)
    return rendered.replace(source=rendered.source + "; front camera rendered from geometry")
