"""Training/evaluation samples: shards + vocabulary labels + mined hard negatives → tensors.

Each sample holds the observation features (the only thing the online path sees), and the targets: the future
frame, the expert, the vocabulary's labels in this scene (for looking up the labels of the proposals the model picks)
and the scene's hard negatives with their labels. When no label directory is given, the vocabulary is labelled
online inside the DataLoader worker with the label stage's public function.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dawam.features import CameraCrop, decode_frame, observation_features
from dawam_core.io import ArtifactError
from pipeline.formats.shard import SceneDataset
from pipeline.pdm.labels import LabelCol


def label_columns(factors: tuple[str, ...]) -> tuple[str, ...]:
    """Model label columns: factors in model order, then the utility (PDMS)."""
    return tuple(factors) + (LabelCol.PDMS.name,)


def select_columns(labels: np.ndarray, have: list[str], want: tuple[str, ...], where: str = "") -> np.ndarray:
    """Pick columns by name from a (..., len(have)) label array."""
    missing = [w for w in want if w not in have]
    if missing:
        raise ValueError(f"{where}: label columns {missing} not available (have {have})")
    return labels[..., [have.index(w) for w in want]]


def shard_name_hashes(shard_dir: str | Path) -> dict[str, str]:
    """``{shard file name: shard_sha256}`` from a shard manifest: what the label and negative tables compare their
    per-shard ``shard_sha256`` with (they key shards by file name)."""
    from pipeline.stages.label import shard_hashes

    return {Path(f).name: sha for f, sha in shard_hashes(Path(shard_dir)).items()}


def open_label_table(labels: str | Path, shards: str | Path, vocab_sha256: str | None) -> Any:
    """The label stage's table, checked against the vocabulary (sha256) and the shards (their manifest hashes)."""
    from pipeline.formats.labels import LabelTable

    return LabelTable(labels, vocab_sha256=vocab_sha256, shard_sha256=shard_name_hashes(shards))


@dataclass(frozen=True)
class DataPaths:
    shards: Path
    labels: Path | None = None
    negatives: Path | None = None
    vocab_sha256: str | None = None  # sha256 of the vocabulary file: labels must have been computed for it


class PlanningDataset(torch.utils.data.Dataset):
    """One item per scene of ``split``; safe in multi-worker DataLoaders (files open lazily per worker).

    The label and negative tables are opened when the dataset is built, so a label directory of another stage,
    labels of another vocabulary or of other shard versions, and scenes the tables do not cover fail before the
    first step (one-line :class:`ArtifactError`); every label row is also checked for legal values when read.
    """

    def __init__(self, paths: DataPaths, split: str | None, vocab: np.ndarray, *, image_hw: tuple[int, int],
                 factors: tuple[str, ...], max_negatives: int = 16, label_mode: str = "v1", cache: bool = False,
                 camera_crop: CameraCrop = "auto"):
        self.paths = paths
        self.scenes = SceneDataset(paths.shards, split)
        if len(self.scenes) == 0:
            raise ValueError(f"{paths.shards}: no scenes in split {split!r}")
        self.vocab = vocab  # (K, 8, 3): labelled online when the label table lacks a scene
        self.image_hw = image_hw
        self.camera_crop = camera_crop
        self.columns = label_columns(factors)
        self.max_negatives = max_negatives
        self.label_mode = label_mode
        self._labels: Any = None
        self._negatives: Any = None
        ids = self.scenes.scene_ids
        if paths.labels is not None:
            self._labels = open_label_table(paths.labels, paths.shards, paths.vocab_sha256)
            if self._labels.num_candidates != len(vocab):
                raise ArtifactError(f"{paths.labels}: labels cover {self._labels.num_candidates} vocabulary entries, "
                                    f"the vocabulary has {len(vocab)}")
            _check_covered(ids, self._labels, paths.labels, split, "labelled", "label")
        if paths.negatives is not None:
            from pipeline.formats.negatives import NegativeTable

            self._negatives = NegativeTable(paths.negatives, shard_sha256=shard_name_hashes(paths.shards))
            _check_covered(ids, self._negatives, paths.negatives, split, "mined", "mine")
        # decoded samples kept per worker process (small datasets: the first epoch decodes, the rest reuse)
        self.cache = cache
        self._cache: dict[int, dict[str, torch.Tensor]] = {}

    def __len__(self) -> int:
        return len(self.scenes)

    def vocab_labels(self, i: int, scene_id: str) -> np.ndarray:
        """(K, F+1) labels of the vocabulary in scene ``i``, model column order (from the table, validated, or
        computed online when no label directory was given)."""
        table = self._labels
        if table is not None:
            return select_columns(table.vocab_labels(scene_id), table.columns, self.columns, scene_id)
        from pipeline.pdm import label_scenes

        vocab, _ = label_scenes([self.scenes[i]], self.vocab.astype(np.float64), self.label_mode)
        return select_columns(vocab[0], [c.name for c in LabelCol], self.columns, scene_id)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if self.cache and i in self._cache:
            return self._cache[i]
        out = self._load(i)
        if self.cache:
            self._cache[i] = out
        return out

    def _load(self, i: int) -> dict[str, torch.Tensor]:
        obs, expert, future_jpeg = self.scenes.targets(i)
        out = observation_features(obs, self.image_hw, self.camera_crop)
        out["index"] = torch.tensor(i)
        out["future_frame"] = torch.from_numpy(decode_frame(future_jpeg, self.image_hw, obs.scene_id,
                                                                self.camera_crop))
        out["expert"] = torch.from_numpy(np.asarray(expert, np.float32))
        out["vocab_labels"] = torch.from_numpy(self.vocab_labels(i, obs.scene_id).astype(np.float32))
        h = self.max_negatives
        neg_poses = np.zeros((h, 8, 3), np.float32)
        neg_labels = np.zeros((h, len(self.columns)), np.float32)
        neg_valid = np.zeros(h, bool)
        table = self._negatives
        if table is not None and h > 0:
            poses, labels, cols = table.get(obs.scene_id)
            n = min(h, len(poses))
            if n:
                neg_poses[:n] = poses[:n]
                neg_labels[:n] = select_columns(labels[:n], cols, self.columns, obs.scene_id)
                neg_valid[:n] = True
        out["neg_poses"] = torch.from_numpy(neg_poses)
        out["neg_labels"] = torch.from_numpy(neg_labels)
        out["neg_valid"] = torch.from_numpy(neg_valid)
        return out


def _check_covered(ids: list[str], table: Any, where: Path, split: str | None, done: str, stage: str) -> None:
    missing = [sid for sid in ids if sid not in table]
    if missing:
        raise ArtifactError(f"{where}: {len(missing)} of {len(ids)} scenes of split {split!r} were not {done} "
                            f"(first: {missing[0]!r}); run `dawam-pipeline {stage}` on the same shard directory")
