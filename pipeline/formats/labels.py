"""Label directories (``dawam-pipeline label`` output): the files, and the validated reader the trainer uses.

Per shard, under ``labels/<split>/``: ``<stem>.vocab.npy`` (scenes × K × factors, float16) and ``<stem>.expert.npy``
(scenes × factors, float16), columns :class:`pipeline.pdm.LabelCol` (recorded by name in the manifest). The manifest
links the labels to their inputs: ``vocab_sha256`` (the trajectory file labelled) and, per shard, the ``shard_sha256``
of the shard the labels were computed on.

Two kinds of trajectory sets, recorded as ``candidates_kind`` in the manifest (absent in tables written before it
existed: ``vocabulary``):

* ``vocabulary`` (``label --vocab V.npy``): one K×8×3 set labelled in every scene; row k of every scene is entry k of
  the vocabulary whose sha256 is ``vocab_sha256``.
* ``per_scene`` (``label --candidates C.npz``): each scene's own K×8×3 set, keyed by scene id. ``vocab_sha256`` is
  the candidate file's sha256, and the poses labelled are stored beside the labels, row for row, as
  ``<stem>.candidates.npy`` (scenes × K × 8 × 3, float32; ``candidates_file`` in the shard entry), so the labels are
  never read with other candidates. Scenes that had no key are not in the table.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final, Literal

import numpy as np

from dawam_core.io import ArtifactError
from pipeline.formats.per_shard import read_per_shard_manifest, shard_entries
from pipeline.pdm.labels import LabelCol, check_label_values

LABEL_FORMAT_VERSION: Final[int] = 2  # 2: manifest links every shard's labels to the shard's sha256

CandidatesKind = Literal["vocabulary", "per_scene"]
CANDIDATES_KINDS: Final[tuple[str, ...]] = ("vocabulary", "per_scene")
CANDIDATE_POSES: Final[int] = 8  # poses of a per-scene candidate (0.5 s .. 4 s at 2 Hz)
CANDIDATES_DTYPE: Final = np.float32  # stored (and labelled) precision of per-scene candidates, as vocabularies


class LabelFormatError(ArtifactError):
    """A label directory is malformed or does not belong to the given inputs; the message names file and field."""


def open_label_array(path: Path, shape: tuple[int, ...], where: str, dtype: type = np.float16) -> np.ndarray:
    """A label-directory array (memory-mapped), checked for ``dtype`` and ``shape``; ``where`` names the listing."""
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise LabelFormatError(f"{path}: file listed in {where} is missing") from None
    except Exception as e:  # noqa: BLE001 - any unreadable file is named
        raise LabelFormatError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(arr, np.ndarray) or arr.dtype != dtype or arr.shape != shape:
        raise LabelFormatError(f"{path}: {getattr(arr, 'dtype', type(arr).__name__)} {getattr(arr, 'shape', '')}, "
                               f"expected {np.dtype(dtype)} {shape} (from {where})")
    return arr


class LabelTable:
    """Random access to the labels of a label directory by scene id.

    Opening checks the manifest (stage, format version, column schema, the kind of trajectory set, vocabulary hash
    against ``vocab_sha256`` when given, candidate-file hash against ``candidates_sha256`` when given, shard hashes
    against ``shard_sha256`` when given) and every file's dtype and shape; each row read is checked for legal values
    (finite, in range per column), so a corrupt or foreign label never reaches a loss.

    ``vocab_sha256`` is what vocabulary consumers (the trainer, ``dawam eval``) pass: a table of per-scene candidate
    sets is refused then, with a message saying so, since its rows are not vocabulary entries.
    """

    def __init__(self, label_dir: str | Path, *, vocab_sha256: str | None = None,
                 shard_sha256: dict[str, str] | None = None, candidates_sha256: str | None = None):
        self.label_dir = Path(label_dir)
        man, where = read_per_shard_manifest(self.label_dir, stage="label", version_key="label_format_version",
                                             version=LABEL_FORMAT_VERSION, error=LabelFormatError)
        self.columns: list[str] = list(man["columns"])
        kind = man.get("candidates_kind", "vocabulary")
        if kind not in CANDIDATES_KINDS:
            raise LabelFormatError(f"{where}: 'candidates_kind' is {kind!r}, expected one of {list(CANDIDATES_KINDS)}")
        self.kind: CandidatesKind = kind
        self.source = str(man.get("vocab", ""))  # the trajectory file labelled (vocabulary .npy or candidate .npz)
        self.vocab_sha256: str = str(man.get("vocab_sha256", ""))  # its sha256
        if vocab_sha256 is not None:
            if self.kind == "per_scene":
                raise LabelFormatError(
                    f"{where}: labels of per-scene candidate sets ({self.source}), not of a vocabulary: this use "
                    "needs vocabulary labels (dawam-pipeline label --vocab VOCAB.npy)")
            if self.vocab_sha256 != vocab_sha256:
                raise LabelFormatError(f"{where}: labels were computed for vocabulary {self.source} "
                                       f"(sha256 {self.vocab_sha256[:12]}…), not the given one (sha256 "
                                       f"{vocab_sha256[:12]}…): pass the vocabulary the labels were made with")
        if candidates_sha256 is not None:
            if self.kind != "per_scene":
                raise LabelFormatError(f"{where}: labels of the vocabulary {self.source}, not of per-scene candidate "
                                       "sets (dawam-pipeline label --candidates FILE.npz)")
            if self.vocab_sha256 != candidates_sha256:
                raise LabelFormatError(f"{where}: labels were computed for candidate file {self.source} "
                                       f"(sha256 {self.vocab_sha256[:12]}…), not the given one (sha256 "
                                       f"{candidates_sha256[:12]}…)")
        shape = man.get("vocab_shape")
        if not (isinstance(shape, list) and len(shape) == 3 and all(isinstance(v, int) for v in shape)
                and shape[0] > 0 and shape[2] == 3):
            raise LabelFormatError(f"{where}: 'vocab_shape' is {shape!r}, expected [K, T, 3]")
        if self.kind == "per_scene" and shape[1] != CANDIDATE_POSES:
            raise LabelFormatError(f"{where}: 'vocab_shape' is {shape!r}, expected [K, {CANDIDATE_POSES}, 3] for "
                                   "per-scene candidate sets")
        self.num_candidates = int(shape[0])
        self._by_scene: dict[str, tuple[int, int]] = {}
        self._vocab: list[np.ndarray] = []
        self._expert: list[np.ndarray] = []
        self._cands: list[np.ndarray] = []
        self._files: list[Path] = []
        self._cand_files: list[Path] = []
        keys = ("vocab_file", "expert_file") + (("candidates_file",) if self.kind == "per_scene" else ())
        for si, _, ids, files in shard_entries(man, where, self.label_dir, keys, shard_sha256, LabelFormatError,
                                               "label"):
            n = len(ids)
            self._vocab.append(open_label_array(files[0], (n, self.num_candidates, len(LabelCol)), where))
            self._expert.append(open_label_array(files[1], (n, len(LabelCol)), where))
            if self.kind == "per_scene":
                self._cands.append(open_label_array(files[2], (n, self.num_candidates, CANDIDATE_POSES, 3), where,
                                                    CANDIDATES_DTYPE))
                self._cand_files.append(files[2])
            self._files.append(files[0])
            self._by_scene.update((sid, (si, r)) for r, sid in enumerate(ids))

    def __contains__(self, scene_id: str) -> bool:
        return scene_id in self._by_scene

    def __len__(self) -> int:
        return len(self._by_scene)

    def _at(self, scene_id: str) -> tuple[int, int]:
        try:
            return self._by_scene[scene_id]
        except KeyError:
            raise KeyError(f"{self.label_dir}: scene {scene_id!r} has no labels (label the shards it comes from"
                           + (", with a candidate set for it" if self.kind == "per_scene" else "") + ")") from None

    def _row(self, arrays: list[np.ndarray], scene_id: str, what: str) -> np.ndarray:
        si, r = self._at(scene_id)
        row = np.asarray(arrays[si][r], np.float32)
        try:
            check_label_values(row, f"{self._files[si]}: scene {scene_id} ({what})")
        except ValueError as e:
            raise LabelFormatError(str(e)) from None
        return row

    def candidate_labels(self, scene_id: str) -> np.ndarray:
        """(K, F) float32 labels of the scene's candidates in candidate order (either kind of table)."""
        return self._row(self._vocab, scene_id, "candidate labels")

    def vocab_labels(self, scene_id: str) -> np.ndarray:
        """(K, F) float32 labels of the vocabulary in one scene; refused for a table of per-scene candidate sets."""
        if self.kind == "per_scene":
            raise LabelFormatError(f"{self.label_dir}: labels of per-scene candidate sets ({self.source}), not of a "
                                   "vocabulary: read them with candidate_labels() and candidates()")
        return self._row(self._vocab, scene_id, "vocabulary labels")

    def candidates(self, scene_id: str) -> np.ndarray:
        """(K, 8, 3) float32 poses the scene's labels belong to (per-scene candidate tables only)."""
        if self.kind != "per_scene":
            raise LabelFormatError(f"{self.label_dir}: labels of the vocabulary {self.source}: every scene's "
                                   "candidates are that vocabulary's entries")
        si, r = self._at(scene_id)
        poses = np.array(self._cands[si][r], np.float32)
        if not np.all(np.isfinite(poses)):
            raise LabelFormatError(f"{self._cand_files[si]}: scene {scene_id}: stored candidates hold NaN/inf")
        return poses

    def expert_labels(self, scene_id: str) -> np.ndarray:
        """(F,) float32 labels of the scene's expert."""
        return self._row(self._expert, scene_id, "expert labels")
