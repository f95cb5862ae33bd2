"""Mined negatives (``dawam-pipeline mine`` output): the file layout, its writer's packing, and the validated reader.

Per shard, under ``negatives/<split>/``: ``<stem>.npz`` (no pickle) holding the arrays of :data:`NEG_ARRAYS`. The
manifest lists every shard with its scene ids, ``shard_sha256`` and ``neg_file``, plus the label ``columns``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Final

import numpy as np

from dawam_core.io import ArtifactError
from pipeline.formats.per_shard import read_per_shard_manifest, shard_entries
from pipeline.mining import FAILURE_NAMES, SceneNegatives
from pipeline.pdm.labels import LabelCol, check_label_values
from pipeline.types import FUTURE_POSES, Scene

MINE_FORMAT_VERSION: Final[int] = 2  # 2: validated reader, deterministic npz bytes


class NegativesFormatError(ArtifactError):
    """A negatives directory or file is malformed; the message names the file and array."""


# Arrays of a negatives file (H = negatives of the shard, S = scenes of the shard, F = label columns).
NEG_ARRAYS: Final[dict[str, str]] = {
    "scene_row": "(H,) int32 row of the scene in the shard",
    "poses": "(H, 8, 3) float32 rear-axle x, y, yaw at 0.5 .. 4.0 s, scene (t0 rear-axle) frame",
    "labels": "(H, F) float32 PDM labels, columns = manifest 'columns' (LabelCol)",
    "dist_m": "(H,) float32 distance to the expert (config 'distance')",
    "failure": "(H,) str primary failure kind (FAILURE_NAMES)",
    "failure_mask": "(H,) int8 bit 1 << FailureKind of every qualifying kind",
    "first_failure_s": "(H,) float32 time after t0 when the primary failure starts (nan: pdms_drop / unknown)",
    "agent_index": "(H,) int32 agent slot in scene.world involved in the failure (-1 none)",
    "agent_id": "(H,) str track id of that agent ('' none)",
    "source": "(H,) str 'bank' or 'perturbation'",
    "bank_index": "(H,) int64 row in the bank (-1 for perturbations)",
    "bank_kind": "(H,) int8 bank SourceKind of the entry (-1 for perturbations)",
    "perturb_params": "(H, 3) float32 PerturbCol (identity 0, 1, 0 for bank entries)",
    "scene_id": "(S,) str scene ids in shard order",
    "scene_expert_labels": "(S, F) float32 the expert's labels in its scene",
    "scene_bank_candidates": "(S,) int32 bank entries labelled per scene",
    "scene_perturb_candidates": "(S,) int32 perturbed expert copies labelled per scene",
}


def pack_negatives(scenes: list[Scene], results: list[SceneNegatives], columns: list[str]) -> dict[str, np.ndarray]:
    """The arrays of one shard's negatives file (:data:`NEG_ARRAYS`) from per-scene mining results."""
    f = len(columns)
    rows = [np.full(len(r.dist_m), si, np.int32) for si, r in enumerate(results)]

    def cat(name: str, empty: np.ndarray) -> np.ndarray:
        parts = [getattr(r, name) for r in results if len(r.dist_m)]
        return np.concatenate(parts, 0) if parts else empty

    kinds = cat("kind", np.zeros(0, np.int8))
    bank_index = cat("bank_index", np.zeros(0, np.int64))
    out = {
        "scene_row": np.concatenate(rows) if rows else np.zeros(0, np.int32),
        "poses": cat("poses", np.zeros((0, FUTURE_POSES, 3), np.float32)),
        "labels": cat("labels", np.zeros((0, f), np.float32)),
        "dist_m": cat("dist_m", np.zeros(0, np.float32)),
        "failure": np.array([FAILURE_NAMES[k] for k in kinds.tolist()], dtype="<U16"),
        "failure_mask": cat("failure_mask", np.zeros(0, np.int8)),
        "first_failure_s": cat("first_failure_s", np.zeros(0, np.float32)),
        "agent_index": cat("agent_index", np.zeros(0, np.int32)),
        "agent_id": cat("agent_id", np.zeros(0, "<U1")).astype(str),
        "source": np.where(bank_index >= 0, "bank", "perturbation").astype("<U12"),
        "bank_index": bank_index,
        "bank_kind": cat("bank_kind", np.zeros(0, np.int8)),
        "perturb_params": cat("perturb_params", np.zeros((0, 3), np.float32)),
        "scene_id": np.array([s.obs.scene_id for s in scenes], dtype=str) if scenes else np.zeros(0, "<U1"),
        "scene_expert_labels": (np.stack([r.expert_labels for r in results]) if results
                                else np.zeros((0, f), np.float32)).astype(np.float32),
        "scene_bank_candidates": np.array([r.num_bank for r in results], np.int32),
        "scene_perturb_candidates": np.array([r.num_perturb for r in results], np.int32),
    }
    out["columns"] = np.array(columns, dtype=str)
    return out


def load_negatives_file(path: Path, scene_ids: list[str]) -> dict[str, np.ndarray]:
    """One shard's negatives, validated against :data:`NEG_ARRAYS` and the manifest's scene ids."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arr = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: negatives file listed in the manifest is missing") from None
    except Exception as e:  # noqa: BLE001 - name the file on any corruption
        raise NegativesFormatError(f"{path}: unreadable negatives file ({type(e).__name__}: {e})") from None
    missing = [k for k in NEG_ARRAYS if k not in arr]
    if missing:
        raise NegativesFormatError(f"{path}: missing arrays {missing}")
    h, s, f = len(arr["scene_row"]), len(scene_ids), len(LabelCol)
    shapes = {"poses": (h, FUTURE_POSES, 3), "labels": (h, f), "perturb_params": (h, 3), "scene_expert_labels": (s, f),
              "scene_id": (s,), "scene_bank_candidates": (s,), "scene_perturb_candidates": (s,)}
    shapes |= {k: (h,) for k in ("dist_m", "failure", "failure_mask", "first_failure_s", "agent_index", "agent_id",
                                 "source", "bank_index", "bank_kind")}
    for k, shape in shapes.items():
        if arr[k].shape != shape:
            raise NegativesFormatError(f"{path}: '{k}' has shape {arr[k].shape}, expected {shape}")
    if arr["scene_id"].astype(str).tolist() != scene_ids:
        raise NegativesFormatError(f"{path}: 'scene_id' differs from the scene ids the manifest lists")
    rows = arr["scene_row"]
    if h and (rows.min() < 0 or rows.max() >= s or np.any(np.diff(rows) < 0)):
        raise NegativesFormatError(f"{path}: 'scene_row' must be sorted row numbers in 0..{s - 1}")
    for k in ("poses", "dist_m"):
        if not np.all(np.isfinite(arr[k])):
            raise NegativesFormatError(f"{path}: '{k}' holds NaN/inf")
    if not set(arr["failure"].astype(str).tolist()) <= set(FAILURE_NAMES):
        raise NegativesFormatError(f"{path}: 'failure' holds kinds outside {list(FAILURE_NAMES)}")
    try:
        check_label_values(arr["labels"], f"{path}: 'labels'")
        check_label_values(arr["scene_expert_labels"], f"{path}: 'scene_expert_labels'")
    except ValueError as e:
        raise NegativesFormatError(str(e)) from None
    return arr


class NegativeTable:
    """Random access to mined negatives by scene id (for the trainer's DataLoader and ``inspect``).

    The manifest is read and checked at construction (stage, format version, column schema, shard hashes against
    ``shard_sha256`` when given); each shard's ``.npz`` is loaded on first use *in the current process* (nothing
    opened crosses a ``fork``) and checked whole: every array present with its shape, rows consistent, poses and
    labels finite and legal. Arrays are kept (they are small: <= max_per_scene rows per scene).
    """

    def __init__(self, neg_dir: str | Path, *, shard_sha256: dict[str, str] | None = None):
        self.neg_dir = Path(neg_dir)
        man, where = read_per_shard_manifest(self.neg_dir, stage="mine", version_key="mine_format_version",
                                             version=MINE_FORMAT_VERSION, error=NegativesFormatError)
        self.columns: list[str] = list(man["columns"])
        self.manifest = man
        self._files: list[Path] = []
        self._ids: list[list[str]] = []
        self._by_scene: dict[str, tuple[int, int]] = {}
        for si, _, ids, (neg_file,) in shard_entries(man, where, self.neg_dir, ("neg_file",), shard_sha256,
                                                      NegativesFormatError, "mine"):
            self._files.append(neg_file)
            self._ids.append(ids)
            self._by_scene.update((sid, (si, r)) for r, sid in enumerate(ids))
        self._cache: dict[int, dict[str, np.ndarray]] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self._by_scene)

    def __contains__(self, scene_id: str) -> bool:
        return scene_id in self._by_scene

    @property
    def scene_ids(self) -> list[str]:
        return list(self._by_scene)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_cache"] = {}
        return state

    def _shard(self, si: int) -> dict[str, np.ndarray]:
        if os.getpid() != self._pid:
            self._cache, self._pid = {}, os.getpid()
        arr = self._cache.get(si)
        if arr is None:
            arr = load_negatives_file(self._files[si], self._ids[si])
            arr["_bounds"] = np.searchsorted(arr["scene_row"], np.arange(len(arr["scene_id"]) + 1))
            self._cache[si] = arr
        return arr

    def record(self, scene_id: str) -> dict[str, np.ndarray]:
        """Every per-negative array of one scene, plus ``expert_labels`` and candidate counts."""
        if scene_id not in self._by_scene:
            raise KeyError(f"{self.neg_dir}: scene {scene_id!r} was not mined")
        si, r = self._by_scene[scene_id]
        arr = self._shard(si)
        a, b = int(arr["_bounds"][r]), int(arr["_bounds"][r + 1])
        out = {k: arr[k][a:b] for k in NEG_ARRAYS if not k.startswith("scene_")}
        out["expert_labels"] = arr["scene_expert_labels"][r]
        out["bank_candidates"] = arr["scene_bank_candidates"][r]
        out["perturb_candidates"] = arr["scene_perturb_candidates"][r]
        return out

    def get(self, scene_id: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """``(poses (H, 8, 3) float32, labels (H, F) float32, columns)``; H = 0 when the scene has no negative.

        Raises:
            KeyError: the scene was not part of the mined shards.
        """
        rec = self.record(scene_id)
        return (np.ascontiguousarray(rec["poses"], np.float32), np.ascontiguousarray(rec["labels"], np.float32),
                self.columns)
