"""Layout of the trajectory bank: versions, time grids, named columns, metadata fields and file names.

A bank entry is one future ego trajectory in the **t0 rear-axle frame** of the scene it came from (x forward, y left,
metres; yaw in radians, counter-clockwise). The pose at t0 is the origin ``(0, 0, 0)`` and is *not* stored:

* 2 Hz: ``POSES_2HZ`` poses at ``t = 0.5, 1.0, ..., 4.0 s`` (``DT_2HZ_S``), the NAVSIM planning horizon.
* 10 Hz: ``POSES_10HZ`` poses at ``t = 0.1, 0.2, ..., 4.0 s`` (``DT_10HZ_S``); the 2 Hz poses are rows 4, 9, ..., 39.

This module imports nothing but numpy; see ``docs/bank.md`` for the file formats.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Final

import numpy as np

BANK_VERSION: Final[int] = 1
POSES_2HZ: Final[int] = 8
POSES_10HZ: Final[int] = 40
DT_2HZ_S: Final[float] = 0.5
DT_10HZ_S: Final[float] = 0.1
HORIZON_S: Final[float] = POSES_2HZ * DT_2HZ_S  # 4.0 s
STRIDE_10HZ_TO_2HZ: Final[int] = POSES_10HZ // POSES_2HZ  # 5 steps of 0.1 s per 0.5 s

# File names inside a bank directory.
POSES_FILE: Final[str] = "bank.npy"  # (N, 8, 3) float32
POSES_10HZ_FILE: Final[str] = "bank_10hz.npy"  # (N, 40, 3) float32
META_FILE: Final[str] = "bank_meta.npz"  # one (N,) array per metadata field, no pickle
INFO_FILE: Final[str] = "bank.json"  # version, counts, hashes, free-form build info; written last


def vocab_filename(k: int) -> str:
    """File name of the K-entry vocabulary inside a bank directory: ``vocab_{K}.npy``, (K, 8, 3) float32."""
    return f"vocab_{int(k)}.npy"


class TrajCol(IntEnum):
    """Columns of bank poses ``(N, T, 3)``: rear-axle x, y (m) and yaw (rad) in the t0 rear-axle frame."""

    X = 0
    Y = 1
    YAW = 2


class SourceKind(IntEnum):
    """How a bank entry was made (metadata field ``kind``). ``param`` holds the perturbation parameter."""

    EXPERT = 0  # a logged expert future; param = 0
    MIRRORED = 1  # an expert mirrored about the x axis (y, yaw negated); param = 0
    LATERAL = 2  # an expert shifted sideways; param = final lateral offset in m (+ = left)
    LONGITUDINAL = 3  # an expert re-timed along its own path; param = progress scale (1 = unchanged)
    HEADING = 4  # an expert rotated about the t0 pose; param = yaw offset in rad (+ = counter-clockwise)


class Command(IntEnum):
    """Driving command stored in metadata field ``command``.

    The values are those of ``pipeline.types.DrivingCommand`` (NAVSIM's one-hot order); ``bank`` may not import
    ``pipeline``, so they are repeated here and a test checks that both agree.
    """

    LEFT = 0
    STRAIGHT = 1
    RIGHT = 2
    UNKNOWN = 3


# A mirrored trajectory turns the other way, so its command swaps LEFT <-> RIGHT (index = old command).
MIRRORED_COMMAND: Final[np.ndarray] = np.array([Command.RIGHT, Command.STRAIGHT, Command.LEFT, Command.UNKNOWN],
                                               dtype=np.int8)

# Required metadata fields: name -> numpy dtype kind ("U" unicode string, "f" float, "i" signed int) and the dtype
# they are stored with. Extra fields are allowed (numeric or unicode, one value per entry).
META_FIELDS: Final[dict[str, tuple[str, str]]] = {
    "log_id": ("U", "str"),  # log the expert came from
    "scene_id": ("U", "str"),  # scene (token) the expert came from
    "speed_mps": ("f", "float32"),  # ego speed at t0
    "command": ("i", "int8"),  # Command value at t0
    "kind": ("i", "int8"),  # SourceKind value
    "param": ("f", "float32"),  # perturbation parameter, see SourceKind
}
# Optional field written by bank.augment.augment_experts: row of the expert an entry was derived from.
PARENT_FIELD: Final[str] = "parent"
