"""The label schema, in one place: factor columns, their legal values, the report orders, and the label record.

Every artifact that stores labels (label stage arrays, mined negatives) stores them in :class:`LabelCol` order and
records the column names; readers check both the names and the values with :func:`check_label_values`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Final

import numpy as np


class LabelCol(IntEnum):
    """Columns of :meth:`Labels.matrix`. The first seven are NAVSIM v1.1's PDMS columns; TLC, LK, HC (v2 extras) are
    appended after them and are NaN in v1 mode. In v2 mode the PDMS column holds EPDMS without EC."""

    NC = 0
    DAC = 1
    DDC = 2
    EP = 3
    TTC = 4
    C = 5
    PDMS = 6
    TLC = 7
    LK = 8
    HC = 9


@dataclass(frozen=True)
class Labels:
    """Per-candidate labels, arrays of shape (K,) in candidate order.

    ``collision_step``/``ttc_step``/``dac_step`` are the first 0.1 s step of an at-fault collision / TTC violation /
    off-road corner (inf = none); ``collision_agent`` / ``ttc_agent`` index the scene's agents involved in that
    collision / TTC violation (-1 = none). In v1 mode ``tlc``,
    ``lk``, ``hc`` are NaN and ``epdms`` equals ``pdms``; in v2 mode ``pdms`` is EPDMS without EC (= ``epdms``).
    ``timings_s`` holds the wall time per stage of the call that produced them.
    """

    mode: str
    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    ep: np.ndarray
    ttc: np.ndarray
    c: np.ndarray
    pdms: np.ndarray
    progress_raw_m: np.ndarray
    collision_step: np.ndarray
    ttc_step: np.ndarray
    collision_agent: np.ndarray
    dac_step: np.ndarray
    tlc: np.ndarray
    lk: np.ndarray
    hc: np.ndarray
    epdms: np.ndarray
    ttc_agent: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    timings_s: dict = field(default_factory=dict, compare=False)

    def matrix(self, dtype=np.float32) -> np.ndarray:
        """(K, len(LabelCol)) in :class:`LabelCol` order."""
        cols = [self.nc, self.dac, self.ddc, self.ep, self.ttc, self.c, self.pdms, self.tlc, self.lk, self.hc]
        return np.stack(cols, axis=1).astype(dtype)

    def __len__(self) -> int:
        return int(self.nc.shape[0])


# Version of the labeler's rules and outputs: part of the label and mine stages' unit keys, so that artifacts made by
# an older labeler are recomputed, not resumed. 2: the EP reference is NAVSIM's PDM-Closed; TTC reports its agent.
LABELER_VERSION: Final[int] = 2

# Columns as the NAVSIM leaderboard reports them, and the pass/fail factors (value 1 = pass).
REPORT_COLUMNS: Final[tuple[str, ...]] = ("NC", "DAC", "EP", "TTC", "C", "PDMS")
PASS_FAIL_COLUMNS: Final[tuple[str, ...]] = ("NC", "DAC", "DDC", "TTC", "C")
LABEL_COLUMNS: Final[tuple[str, ...]] = tuple(c.name for c in LabelCol)
# NAVSIM v1.1's PDMS from its factors: the multipliers times the weighted mean of the others (docs/pdm_labels.md).
PDMS_V1_MULTIPLIERS: Final[tuple[str, ...]] = ("NC", "DAC")
PDMS_V1_WEIGHTS: Final[dict[str, float]] = {"EP": 5.0, "TTC": 5.0, "C": 2.0}

# Legal values per column: a finite set for the discrete factors, None for continuous ones in [0, 1]. The v2 extras
# (TLC, LK, HC) are NaN in v1 labels.
_DISCRETE: Final[dict[str, tuple[float, ...]]] = {
    "NC": (0.0, 0.5, 1.0), "DAC": (0.0, 1.0), "DDC": (0.0, 0.5, 1.0), "TTC": (0.0, 1.0), "C": (0.0, 1.0),
    "TLC": (0.0, 1.0), "LK": (0.0, 1.0), "HC": (0.0, 1.0),
}
_MAY_BE_NAN: Final[frozenset[str]] = frozenset({"TLC", "LK", "HC"})


def check_columns(columns: list[str] | tuple[str, ...], where: str) -> None:
    """The stored column names must be this toolkit's schema, in order."""
    if tuple(columns) != LABEL_COLUMNS:
        raise ValueError(f"{where}: label columns {list(columns)} differ from this toolkit's {list(LABEL_COLUMNS)}")


def check_label_values(values: np.ndarray, where: str) -> None:
    """``values`` (..., len(LabelCol)) holds legal labels: finite (NaN only in the v2 extras), each column within
    its range or value set. Raises ``ValueError`` naming the column, the first bad value and ``where``."""
    v = np.asarray(values, np.float32)
    if v.shape[-1:] != (len(LabelCol),):
        raise ValueError(f"{where}: labels have {v.shape[-1] if v.ndim else 0} columns, expected {len(LabelCol)}")
    flat = v.reshape(-1, len(LabelCol))
    for col in LabelCol:
        x = flat[:, col]
        nan = np.isnan(x)
        if col.name in _MAY_BE_NAN:
            x = x[~nan]
        elif nan.any() or not np.all(np.isfinite(x)):
            bad = x[~np.isfinite(x)][0]
            raise ValueError(f"{where}: column {col.name} holds {bad} (labels must be finite)")
        allowed = _DISCRETE.get(col.name)
        ok = np.isin(x, np.asarray(allowed, np.float32)) if allowed else (x >= 0.0) & (x <= 1.0)
        if not np.all(ok):
            bad = x[~ok][0]
            want = f"one of {list(allowed)}" if allowed else "in [0, 1]"
            raise ValueError(f"{where}: column {col.name} holds {float(bad):g}, expected {want}")
