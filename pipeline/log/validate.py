"""Validation of layout-v1 logs: the problem record, the error listing every problem, the per-file problem
collector the reader fills, and the checks a :class:`~pipeline.types.LogSegment` must pass before it is written.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.log.layout import (
    BASE_LINK_ORIGINS,
    COMMAND_SOURCES,
    MAX_BOX_SIZE_M,
    MAX_COORD_M,
    MAX_EXTRINSIC_M,
    MAX_IMAGE_SIDE_PX,
    MAX_INTRINSIC,
    MAX_PROBLEMS,
    MAX_SPEED_MPS,
)
from pipeline.types import (
    DRIVABLE_LAYERS,
    LAYOUT_VERSION,
    OBJECT_TYPES,
    AgentCol,
    DrivingCommand,
    LogSegment,
)

# ----------------------------------------------------------------------------------------------------------------
# Errors


@dataclass(frozen=True)
class LogProblem:
    """One validation problem: which file, which topic (or metadata record), at which log time, what is wrong."""

    file: str
    topic: str
    log_time_ns: int | None
    message: str

    def __str__(self) -> str:
        t = "n/a" if self.log_time_ns is None else f"{self.log_time_ns} ns"
        return f"{self.file}: topic {self.topic}, log_time {t}: {self.message}"


class LogValidationError(ValueError):
    """A log violates dawam layout v1. ``problems`` lists what was found (at most :data:`MAX_PROBLEMS`)."""

    def __init__(self, path: str | Path, problems: Sequence[LogProblem], total: int | None = None):
        self.path = str(path)
        self.problems = tuple(problems)
        self.total = len(self.problems) if total is None else total
        lines = [f"{self.path}: {self.total} problem(s) with dawam log layout v{LAYOUT_VERSION}:"]
        lines += [f"  - {p}" for p in self.problems]
        if self.total > len(self.problems):
            lines.append(f"  ... and {self.total - len(self.problems)} more")
        super().__init__("\n".join(lines))

    def __reduce__(self) -> tuple[Any, ...]:  # picklable across worker processes
        return (type(self), (self.path, self.problems, self.total))


class Problems:
    """Collects problems for one file, keeping the first :data:`MAX_PROBLEMS` and counting the rest."""

    def __init__(self, file: str):
        self.file = file
        self.items: list[LogProblem] = []
        self.total = 0

    def add(self, topic: str, log_time_ns: int | None, message: str) -> None:
        self.total += 1
        if len(self.items) < MAX_PROBLEMS:  # one line per problem, whatever text an exception carried
            self.items.append(LogProblem(self.file, topic, None if log_time_ns is None else int(log_time_ns),
                                         " ".join(message.split("\n"))))

    def raise_if_any(self) -> None:
        if self.total:
            raise LogValidationError(self.file, self.items, self.total)



def _check_z(bad: list[str], name: str, z_m: Any, n: int, required: bool = False) -> None:
    """Optional per-vertex heights: empty (unknown), or (n,) finite values within the coordinate bound."""
    z = np.asarray(z_m)
    if z.size == 0 and not required:
        return
    if z.shape != (n,) or not np.issubdtype(z.dtype, np.number) or not np.all(np.isfinite(z)):
        bad.append(f"{name} must be empty or {n} finite heights (one per point), got shape {z.shape}")
    elif np.any(np.abs(z) > MAX_COORD_M):
        bad.append(f"{name} has heights beyond {MAX_COORD_M:g} m")


def check_log(log: LogSegment) -> list[str]:
    """Problems that would make ``log`` an invalid layout-v1 file (empty when fine)."""
    bad: list[str] = []

    def increasing(name: str, t: np.ndarray) -> None:
        t = np.asarray(t)
        if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
            bad.append(f"{name} must be a 1-D integer array")
        elif t.size and (t[0] < 0 or np.any(np.diff(t) <= 0)):
            bad.append(f"{name} must be non-negative and strictly increasing")

    T = len(log.pose_time_ns)
    increasing("pose_time_ns", log.pose_time_ns)
    if T == 0:
        bad.append("pose_time_ns is empty")
    if np.shape(log.ego_xyz_m) != (T, 3) or np.shape(log.ego_yaw_rad) != (T,):
        bad.append(f"ego_xyz_m {np.shape(log.ego_xyz_m)} / ego_yaw_rad {np.shape(log.ego_yaw_rad)} must be "
                   f"({T}, 3) / ({T},)")
    elif not (np.all(np.isfinite(log.ego_xyz_m)) and np.all(np.isfinite(log.ego_yaw_rad))):
        bad.append("non-finite ego pose")
    elif np.any(np.abs(log.ego_xyz_m) > MAX_COORD_M):
        bad.append(f"ego position beyond {MAX_COORD_M:g} m")
    ag = log.agents
    increasing("agents.time_ns", ag.time_ns)
    if ag.num_frames == 0:
        bad.append("agents has no frames: write one (possibly empty) snapshot per annotation time")
    A = len(ag.track_id)
    fs = np.asarray(ag.frame_start)
    if fs.shape != (ag.num_frames + 1,) or fs[0] != 0 or fs[-1] != A or np.any(np.diff(fs) < 0):
        bad.append("agents.frame_start must be (F+1,) non-decreasing from 0 to len(track_id)")
    elif np.shape(ag.state) != (A, len(AgentCol)) or np.shape(ag.category) != (A,):
        bad.append(f"agents.state {np.shape(ag.state)} / category {np.shape(ag.category)} must be ({A}, 9) / ({A},)")
    else:
        geom = ag.state[:, AgentCol.CX:AgentCol.HEIGHT + 1]
        if not np.all(np.isfinite(geom)):
            bad.append("non-finite agent box (centre, yaw or size)")
        if np.any(geom[:, AgentCol.LENGTH:] <= 0):
            bad.append("agent box sizes must be > 0")
        with np.errstate(invalid="ignore"):
            if np.any(np.abs(geom[:, AgentCol.CX:AgentCol.CZ + 1]) > MAX_COORD_M):
                bad.append(f"agent box centre beyond {MAX_COORD_M:g} m")
            if np.any(geom[:, AgentCol.LENGTH:] > MAX_BOX_SIZE_M):
                bad.append(f"agent box size above {MAX_BOX_SIZE_M:g} m")
        if np.any(np.isinf(ag.state[:, AgentCol.VX:])):
            bad.append("infinite agent velocity (use NaN for unknown)")
        elif np.any(np.abs(np.nan_to_num(ag.state[:, AgentCol.VX:])) > MAX_SPEED_MPS):
            bad.append(f"agent velocity component above {MAX_SPEED_MPS:g} m/s")
        unknown = sorted(set(np.asarray(ag.category).tolist()) - set(OBJECT_TYPES))
        if unknown:
            bad.append(f"unknown agent categories {unknown} (allowed: {list(OBJECT_TYPES)})")
        if A:
            frame_of_row = np.repeat(np.arange(ag.num_frames), np.diff(fs))
            keys = np.char.add(np.char.add(frame_of_row.astype(str), "\x00"), np.asarray(ag.track_id).astype(str))
            if np.unique(keys).size != A:
                bad.append("duplicate track ids within an agent frame")
            if np.any(np.char.str_len(np.asarray(ag.track_id).astype(str)) == 0):
                bad.append("empty track id")
    for kind, polys in (("drivable", log.map.drivable), ("crosswalk", log.map.crosswalks)):
        for p in polys:
            xy = np.asarray(p.xy)
            if xy.ndim != 2 or xy.shape[0] < 3 or xy.shape[1] != 2 or not np.all(np.isfinite(xy)):
                bad.append(f"{kind} polygon {p.poly_id!r} needs >= 3 finite (x, y) vertices, got {xy.shape}")
            elif np.any(np.abs(xy) > MAX_COORD_M):
                bad.append(f"{kind} polygon {p.poly_id!r} has vertices beyond {MAX_COORD_M:g} m")
            else:
                _check_z(bad, f"{kind} polygon {p.poly_id!r} z_m", p.z_m, xy.shape[0])
            if not p.poly_id:
                bad.append(f"empty {kind} polygon id")
        ids = [p.poly_id for p in polys]
        if len(set(ids)) != len(ids):
            bad.append(f"duplicate {kind} polygon ids")
    for p in log.map.drivable:
        if p.layer not in DRIVABLE_LAYERS:
            bad.append(f"drivable polygon {p.poly_id!r} has layer {p.layer!r}, expected one of {DRIVABLE_LAYERS}")
    lane_ids = [ln.lane_id for ln in log.map.lanes]
    if len(set(lane_ids)) != len(lane_ids):
        bad.append("duplicate lane ids")
    for ln in log.map.lanes:
        if "," in ln.lane_id or not ln.lane_id:
            bad.append(f"lane id {ln.lane_id!r} must be non-empty and contain no comma")
        for name in ("left_xy", "right_xy", "center_xy"):
            xy = np.asarray(getattr(ln, name))
            if xy.ndim != 2 or xy.shape[0] < 2 or xy.shape[1] != 2 or not np.all(np.isfinite(xy)):
                bad.append(f"lane {ln.lane_id!r} {name} needs >= 2 finite (x, y) points, got {xy.shape}")
            elif np.any(np.abs(xy) > MAX_COORD_M):
                bad.append(f"lane {ln.lane_id!r} {name} has points beyond {MAX_COORD_M:g} m")
            elif ln.has_z:  # all three lines have heights, or none
                _check_z(bad, f"lane {ln.lane_id!r} {name[:-3]}_z_m", getattr(ln, f"{name[:-3]}_z_m"), xy.shape[0],
                         required=True)
    increasing("command_time_ns", log.command_time_ns)
    if log.command_source not in COMMAND_SOURCES:
        bad.append(f"command_source {log.command_source!r} must be one of {list(COMMAND_SOURCES)}")
    if np.shape(log.command) != np.shape(log.command_time_ns):
        bad.append("command and command_time_ns lengths differ")
    elif np.any((np.asarray(log.command) < 0) | (np.asarray(log.command) > max(DrivingCommand))):
        bad.append("command values must be DrivingCommand values 0..3")
    increasing("image_time_ns", log.image_time_ns)
    if len(log.image_jpeg) != len(log.image_time_ns):
        bad.append("image_jpeg and image_time_ns lengths differ")
    if len(log.image_jpeg) and log.camera is None:
        bad.append("images need a camera (LogSegment.camera is None)")
    if log.camera is not None:
        cam = log.camera
        R = np.asarray(cam.ego_from_cam, np.float64)[:3, :3]
        K = np.asarray(cam.K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or np.any(np.abs(K) > MAX_INTRINSIC) \
                or not (K[0, 0] > 0 and K[1, 1] > 0):
            bad.append(f"camera.K must be a finite (3, 3) matrix with fx, fy > 0 and entries within "
                       f"{MAX_INTRINSIC:g}")
        E = np.asarray(cam.ego_from_cam, np.float64)
        if E.shape != (4, 4) or not np.all(np.isfinite(E)) or not np.allclose(
                R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
            bad.append("camera.ego_from_cam must be a finite (4, 4) rigid transform")
        elif np.any(np.abs(E[:3, 3]) > MAX_EXTRINSIC_M):
            bad.append(f"camera.ego_from_cam translation beyond {MAX_EXTRINSIC_M:g} m")
        if not (0 < cam.width <= MAX_IMAGE_SIDE_PX and 0 < cam.height <= MAX_IMAGE_SIDE_PX):
            bad.append(f"camera width/height must be in 1..{MAX_IMAGE_SIDE_PX}")
    if log.base_link_origin not in BASE_LINK_ORIGINS:
        bad.append(f"base_link_origin {log.base_link_origin!r} must be one of {BASE_LINK_ORIGINS}")
    for name, val in vars(log.ego).items():
        lo = -MAX_BOX_SIZE_M if name == "rear_axle_to_center_m" else 0.0
        if isinstance(val, bool) or not (isinstance(val, (int, float, np.number)) and lo < val <= MAX_BOX_SIZE_M):
            bad.append(f"ego.{name} = {val!r} must be in ({lo:g}, {MAX_BOX_SIZE_M:g}] m")
    return bad


