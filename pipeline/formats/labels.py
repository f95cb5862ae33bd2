"""Label directories (``dawam-pipeline label`` output): the files, and the validated reader the trainer uses.

Per shard, under ``labels/<split>/``: ``<stem>.vocab.npy`` (scenes × K × factors, float16) and ``<stem>.expert.npy``
(scenes × factors, float16), columns :class:`pipeline.pdm.LabelCol` (recorded by name in the manifest). The manifest
links the labels to their inputs: ``vocab_sha256`` (the trajectory set labelled) and, per shard, the ``shard_sha256``
of the shard the labels were computed on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

import numpy as np

from dawam_core.io import ArtifactError
from pipeline.formats.per_shard import read_per_shard_manifest, shard_entries
from pipeline.pdm.labels import LabelCol, check_label_values

LABEL_FORMAT_VERSION: Final[int] = 2  # 2: manifest links every shard's labels to the shard's sha256


class LabelFormatError(ArtifactError):
    """A label directory is malformed or does not belong to the given inputs; the message names file and field."""


def _open(path: Path, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise LabelFormatError(f"{path}: label file listed in {where} is missing") from None
    except Exception as e:  # noqa: BLE001 - any unreadable file is named
        raise LabelFormatError(f"{path}: unreadable label file ({type(e).__name__}: {e})") from None
    if arr.dtype != np.float16 or arr.shape != shape:
        raise LabelFormatError(f"{path}: {arr.dtype} {arr.shape}, expected float16 {shape} (from {where})")
    return arr


class LabelTable:
    """Random access to the labels of a label directory by scene id.

    Opening checks the manifest (stage, format version, column schema, vocabulary hash against ``vocab_sha256`` when
    given, shard hashes against ``shard_sha256`` when given) and every file's dtype and shape; each row read is checked
    for legal values (finite, in range per column), so a corrupt or foreign label never reaches a loss.
    """

    def __init__(self, label_dir: str | Path, *, vocab_sha256: str | None = None,
                 shard_sha256: dict[str, str] | None = None):
        self.label_dir = Path(label_dir)
        man, where = read_per_shard_manifest(self.label_dir, stage="label", version_key="label_format_version",
                                             version=LABEL_FORMAT_VERSION, error=LabelFormatError)
        self.columns: list[str] = list(man["columns"])
        self.vocab_sha256: str = str(man.get("vocab_sha256", ""))
        if vocab_sha256 is not None and self.vocab_sha256 != vocab_sha256:
            raise LabelFormatError(f"{where}: labels were computed for vocabulary {man.get('vocab')} "
                                   f"(sha256 {self.vocab_sha256[:12]}…), not the given one (sha256 "
                                   f"{vocab_sha256[:12]}…): pass the vocabulary the labels were made with")
        shape = man.get("vocab_shape")
        if not (isinstance(shape, list) and len(shape) == 3):
            raise LabelFormatError(f"{where}: 'vocab_shape' is {shape!r}, expected [K, T, 3]")
        self.num_candidates = int(shape[0])
        self._by_scene: dict[str, tuple[int, int]] = {}
        self._vocab: list[np.ndarray] = []
        self._expert: list[np.ndarray] = []
        self._files: list[Path] = []
        for si, _, ids, (vocab_file, expert_file) in shard_entries(
                man, where, self.label_dir, ("vocab_file", "expert_file"), shard_sha256, LabelFormatError, "label"):
            n = len(ids)
            self._vocab.append(_open(vocab_file, (n, self.num_candidates, len(LabelCol)), where))
            self._expert.append(_open(expert_file, (n, len(LabelCol)), where))
            self._files.append(vocab_file)
            self._by_scene.update((sid, (si, r)) for r, sid in enumerate(ids))

    def __contains__(self, scene_id: str) -> bool:
        return scene_id in self._by_scene

    def __len__(self) -> int:
        return len(self._by_scene)

    def _row(self, arrays: list[np.ndarray], scene_id: str, what: str) -> np.ndarray:
        try:
            si, r = self._by_scene[scene_id]
        except KeyError:
            raise KeyError(f"{self.label_dir}: scene {scene_id!r} has no labels (label the shards it comes from)"
                           ) from None
        row = np.asarray(arrays[si][r], np.float32)
        try:
            check_label_values(row, f"{self._files[si]}: scene {scene_id} ({what})")
        except ValueError as e:
            raise LabelFormatError(str(e)) from None
        return row

    def vocab_labels(self, scene_id: str) -> np.ndarray:
        """(K, F) float32 labels of the vocabulary in one scene."""
        return self._row(self._vocab, scene_id, "vocabulary labels")

    def expert_labels(self, scene_id: str) -> np.ndarray:
        """(F,) float32 labels of the scene's expert."""
        return self._row(self._expert, scene_id, "expert labels")
