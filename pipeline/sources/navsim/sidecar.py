"""Reading ``navsim_<log>.navsim.json`` (written by ``import-navsim`` beside the MCAP log) into the scene specs
``convert`` cuts NAVSIM's scenes from.

The sidecar is read back from disk, so it is validated like any input: every field the scenes need, with its type,
shape and range; one line naming the file and the field. A scene whose route could not be derived at import (its
``metric_cache`` holds an ``error``) is returned as a skip reason, not an exception: one bad scene never fails a log.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Final

import numpy as np

from dawam_core.io import read_json
from pipeline.formats.shard import TOKEN_ID
from pipeline.scenes import NavsimSceneSpec

__all__ = ["SIDECAR_SUFFIX", "SidecarError", "read_navsim_sidecar", "sidecar_path"]

SIDECAR_SUFFIX: Final[str] = ".navsim.json"
_MAX_ABS_M: Final[float] = 1e8


class SidecarError(ValueError):
    """A malformed sidecar; one line naming the file and the field."""


def sidecar_path(log_path: Path) -> Path:
    """``X.navsim.json`` beside ``X.mcap``."""
    return log_path.with_name(log_path.stem + SIDECAR_SUFFIX)


def _str_list(v: Any, where: str) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise SidecarError(f"{where}: expected a list of strings")
    return tuple(v)


def read_navsim_sidecar(path: Path) -> tuple[list[NavsimSceneSpec], dict[str, list[str]]]:
    """The scene specs of a sidecar, and the tokens skipped by reason (``{"navsim_route_error": [...]}``)."""
    try:
        data = read_json(path)
    except Exception as e:  # noqa: BLE001 - any unreadable JSON is one line naming the file
        raise SidecarError(f"{path}: unreadable sidecar: {e}") from None
    if not isinstance(data, dict):
        raise SidecarError(f"{path}: expected a JSON object")
    frames = data.get("frames")
    scenes = data.get("scenes")
    if not isinstance(frames, list) or not isinstance(scenes, list):
        raise SidecarError(f"{path}: fields 'frames' and 'scenes' must be lists")
    by_token: dict[str, dict[str, Any]] = {}
    for i, f in enumerate(frames):
        if not isinstance(f, dict) or not isinstance(f.get("token"), str):
            raise SidecarError(f"{path}: frames[{i}]: expected an object with a string 'token'")
        by_token[f["token"]] = f
    order = [f["token"] for f in frames]
    specs: list[NavsimSceneSpec] = []
    skipped: dict[str, list[str]] = {}
    seen: set[str] = set()
    for i, sc in enumerate(scenes):
        where = f"{path}: scenes[{i}]"
        if not isinstance(sc, dict):
            raise SidecarError(f"{where}: expected an object")
        token, t0_ns = sc.get("token"), sc.get("t0_ns")
        if not isinstance(token, str) or not TOKEN_ID.match(token):
            raise SidecarError(f"{where}.token: {token!r} is not a NAVSIM token (1-64 of A-Z a-z 0-9 _ -)")
        if token in seen:
            raise SidecarError(f"{where}.token: {token} listed twice")
        seen.add(token)
        if not isinstance(t0_ns, int) or isinstance(t0_ns, bool) or t0_ns <= 0:
            raise SidecarError(f"{where}.t0_ns: expected a positive integer, got {t0_ns!r}")
        frame = by_token.get(token)
        if frame is None:
            raise SidecarError(f"{where}.token: {token} is not among the sidecar's frames")
        eds = frame.get("ego_dynamic_state")
        if not (isinstance(eds, list) and len(eds) == 4 and all(isinstance(x, (int, float)) and math.isfinite(x)
                                                                 for x in eds)):
            raise SidecarError(f"{path}: frame {token}: ego_dynamic_state must be 4 finite numbers, got {eds!r}")
        mc = sc.get("metric_cache")
        if not isinstance(mc, dict):
            raise SidecarError(f"{where}.metric_cache: missing (a sidecar from import-navsim before format 2? "
                               "re-run import-navsim)")
        if "error" in mc:
            skipped.setdefault("navsim_route_error", []).append(token)
            continue
        lanes = _str_list(mc.get("route_lane_ids"), f"{where}.metric_cache.route_lane_ids")
        cl = np.asarray(mc.get("centerline"), dtype=np.float64) if isinstance(mc.get("centerline"), list) else None
        if cl is None or cl.ndim != 2 or cl.shape[0] < 2 or cl.shape[1] != 3 or not np.all(np.isfinite(cl)) \
                or np.abs(cl).max() > _MAX_ABS_M:
            raise SidecarError(f"{where}.metric_cache.centerline: expected >= 2 finite rows of x, y, heading")
        # the traffic lights of the scene's keyframes t0, t0 + 0.5 s, ... (those the log has)
        k0 = order.index(token)
        reds = []
        on_route = set(lanes)
        for f in frames[k0:k0 + 11]:
            tl = f.get("traffic_lights", [])
            if not isinstance(tl, list) or not all(isinstance(x, list) and len(x) == 2 and isinstance(x[0], str)
                                                   and isinstance(x[1], bool) for x in tl):
                raise SidecarError(f"{path}: frame {f.get('token')}: traffic_lights must be [lane_connector_id, "
                                   "is_red] pairs")
            reds.append(tuple(lc for lc, red in tl if red and lc in on_route))
        limit = mc.get("speed_limit_mps")
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (int, float))
                                  or not 0 < limit < 100):
            raise SidecarError(f"{where}.metric_cache.speed_limit_mps: expected null or a speed in (0, 100) m/s, "
                               f"got {limit!r}")
        specs.append(NavsimSceneSpec(
            token=token, t0_ns=t0_ns,
            ego_dynamic_state=np.asarray(eds, np.float32).astype(np.float64),
            route_lane_ids=lanes, centerline=cl, keyframe_red_ids=tuple(reds),
            speed_limit_mps=None if limit is None else float(limit)))
    return specs, skipped
