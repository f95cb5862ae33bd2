"""``dawam-pipeline label``: PDM factor labels of a trajectory set in every scene of a shard directory.

Two sources of trajectories, one label layout (:mod:`pipeline.formats.labels`):

* ``--vocab V.npy`` (:func:`run_label`): one K×T×3 set labelled in every scene.
* ``--candidates C.npz`` (:func:`run_label_candidates`): each scene's own K×8×3 set, the npz key being the scene id
  (``Scene.obs.scene_id``; the NAVSIM token for NAVSIM scenes). Every array is validated before anything is
  written; keys that match no scene are reported, scenes without a key are skipped and counted. The sets of each
  shard's scenes are stored beside its labels (``<stem>.candidates.npy``), and that file keys the shard's unit.

Work unit = one shard (:mod:`pipeline.stages.runner`). A shard is relabelled when it, the trajectories labelled in
it (the vocabulary, or its scenes' candidate sets) or the mode/ego changed, or when its label files were deleted or
altered. Before labelling, each shard is checked against the sha256 the shard manifest recorded for it.

The ego footprint is an explicit choice (``ego``): ``log`` scores each scene with the dimensions of the vehicle that
drove it (``Scene.ego_spec``: the Pacifica for NAVSIM and synthetic logs, the Ford Fusion for Argoverse 2);
``pacifica`` scores every scene with NAVSIM's Pacifica (5.176 x 2.297 m), the **NAVSIM-identical** choice. The two
differ only for logs whose vehicle is not a Pacifica (``docs/labels.md``, deliberate differences).
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import zipfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dawam_core.config import field_help, manifest_config
from dawam_core.console import eprint, progress
from dawam_core.io import ArtifactError, atomic_save_npy, atomic_write_bytes, inside, sha256_file
from dawam_core.manifest import read_manifest
from pipeline.formats.labels import (
    CANDIDATE_POSES,
    CANDIDATES_DTYPE,
    LABEL_FORMAT_VERSION,
    open_label_array,
)
from pipeline.formats.shard import ShardEntry, ShardReader, iter_shard, list_shards
from pipeline.pdm import LabelCol, label_scenes
from pipeline.pdm.labels import LABELER_VERSION
from pipeline.stages.runner import Outputs, StageResult, Unit, run_stage, stage_output, write_stage_manifest
from pipeline.types import PACIFICA, Scene

EgoChoice = Literal["log", "pacifica"]

MAX_REACH_M = 1e4  # poses farther than this from t0 are not in a t0 rear-axle frame in metres
# |heading| in the t0 frame: unwrapped headings of tight constant-curvature candidates pass 2π (NAVSIM's own
# candidate sets reach 7.2 rad); four turns in 4 s is no trajectory, so more means degrees or another frame
MAX_HEADING_RAD = 8 * math.pi
SHOW_UNMATCHED = 5  # unmatched candidate keys named in messages (the manifest keeps the first 20)


@dataclass(frozen=True, kw_only=True)
class LabelStageConfig:
    """Config of the label stage (``[label]`` table)."""

    mode: Literal["v1", "v2"] = field_help("v1 = NAVSIM v1.1 PDMS (default), v2 = EPDMS without EC", default="v1")
    ego: EgoChoice = field_help(
        "ego footprint: log = the logged vehicle's dimensions (each scene's ego_spec), pacifica = NAVSIM's Pacifica "
        "for every scene (NAVSIM-identical)", default="log")
    split: str = field_help("label only this split (empty = all)", default="")
    workers: int = field_help("parallel workers (0 = inline)", default=0)
    backend: Literal["", "serial", "process", "ray"] = field_help(
        "executor: process pool or Ray tasks (same per-shard function)", default="")
    force: bool = field_help("relabel shards that are already done", default=False)

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise ValueError("workers must be >= 0")
        if self.ego not in ("log", "pacifica"):
            raise ValueError(f"ego must be 'log' or 'pacifica', got {self.ego!r}")


def pose_problem(arr: Any, num_poses: int | None = None) -> str | None:
    """Why ``arr`` is not a K×T×3 set of float poses (x, y, heading) in a t0 rear-axle frame (``num_poses``: T
    required), or None when it is one. The one check behind ``--vocab`` and ``--candidates``."""
    want = f"K×{num_poses or 'T'}×3"
    if not isinstance(arr, np.ndarray):
        return f"expected {want} poses (x, y, heading), got {type(arr).__name__}"
    if arr.ndim != 3 or arr.shape[2] != 3 or min(arr.shape[:2], default=0) < 1 or \
            (num_poses is not None and arr.shape[1] != num_poses):
        return f"expected {want} poses (x, y, heading), got shape {arr.shape}"
    if not np.issubdtype(arr.dtype, np.floating):
        return f"expected float poses, got dtype {arr.dtype}"
    if not np.all(np.isfinite(arr)):
        return "poses contain NaN/inf"
    reach = float(np.abs(arr[..., :2]).max())
    if reach > MAX_REACH_M:
        return f"poses reach {reach:.3g} m from t0 (expected poses in the t0 rear-axle frame, metres)"
    turn = float(np.abs(arr[..., 2]).max())
    if turn > MAX_HEADING_RAD:
        return (f"headings reach {turn:.3g} (expected radians in the t0 rear-axle frame, |heading| <= 8π; "
                "degrees?)")
    return None


def load_trajectories(path: str | Path) -> np.ndarray:
    """A K×T×3 trajectory set (.npy, no pickle) with a clear error for anything else."""
    path = Path(path)
    if path.is_dir():
        raise ArtifactError(f"{path}: is a directory; pass a K×T×3 .npy file (e.g. BANK/vocab_4096.npy)")
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such trajectory file") from None
    except (ValueError, OSError, EOFError) as e:
        raise ArtifactError(f"{path}: not a plain .npy array ({e})") from None
    if isinstance(arr, np.lib.npyio.NpzFile):
        arr.close()
        raise ArtifactError(f"{path}: is an .npz archive, expected one K×T×3 .npy array (per-scene candidate sets "
                            "go to `label --candidates`)")
    if (why := pose_problem(arr)) is not None:
        raise ArtifactError(f"{path}: {why}")
    return arr.astype(np.float64)


# -- per-scene candidate sets (--candidates) ----------------------------------------------------------------------


@contextmanager
def _open_npz(path: Path) -> Iterator[Any]:
    if path.is_dir():
        raise ArtifactError(f"{path}: is a directory; pass an .npz holding one K×8×3 array per scene id")
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such candidate file") from None
    if magic.startswith(b"\x93NUMPY"):
        raise ArtifactError(f"{path}: is a single .npy array, expected an .npz of per-scene candidate sets (keys = "
                            "scene ids); one set for every scene is `label --vocab`")
    if not magic.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        raise ArtifactError(f"{path}: not an .npz archive (no zip header); write it with numpy.savez")
    try:
        z = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise ArtifactError(f"{path}: unreadable .npz archive ({type(e).__name__}: {e})") from None
    try:
        yield z
    finally:
        z.close()


def _candidate_array(z: Any, path: Path, key: str, k: int | None) -> np.ndarray:
    """The K×8×3 set under ``key``, checked (one-line error naming the file and key), as stored: float32."""
    try:
        arr = z[key]
    except ValueError as e:
        why = ("is an object array (pickled data is refused); store float arrays" if "pickle" in str(e).lower()
               else f"is unreadable ({e})")
        raise ArtifactError(f"{path}: key {key!r} {why}") from None
    except Exception as e:  # noqa: BLE001 - BadZipFile, zlib.error, EOFError, ...: a damaged member is named
        raise ArtifactError(f"{path}: key {key!r} is unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(arr, np.ndarray):
        raise ArtifactError(f"{path}: key {key!r} is not a .npy array member")
    if (why := pose_problem(arr, CANDIDATE_POSES)) is not None:
        raise ArtifactError(f"{path}: key {key!r}: {why}")
    if k is not None and arr.shape[0] != k:
        raise ArtifactError(f"{path}: key {key!r} has {arr.shape[0]} candidates, the first key has {k}: every scene "
                            "needs the same K (pad a short set by repeating one of its candidates)")
    return arr.astype(CANDIDATES_DTYPE)


@dataclass(frozen=True)
class CandidateSets:
    """A validated per-scene candidate file: keys in file order, one K, the file's sha256 and size/mtime when read."""

    path: Path
    sha256: str
    keys: tuple[str, ...]
    num_candidates: int
    stat: tuple[int, int]

    def read(self, keys: Sequence[str]) -> np.ndarray:
        """(len(keys), K, 8, 3) float32 sets of ``keys``, each checked again as it is read."""
        if not keys:
            return np.zeros((0, self.num_candidates, CANDIDATE_POSES, 3), CANDIDATES_DTYPE)
        with _open_npz(self.path) as z:
            return np.stack([_candidate_array(z, self.path, k, self.num_candidates) for k in keys])

    def check_unchanged(self) -> None:
        if _stat(self.path) != self.stat:
            raise ArtifactError(f"{self.path}: changed while it was being read; rerun when it is complete")


def _stat(path: Path) -> tuple[int, int]:
    st = os.stat(path)
    return st.st_size, st.st_mtime_ns


def load_candidate_sets(path: str | Path) -> CandidateSets:
    """Open and check every array of a per-scene candidate file (``np.load(allow_pickle=False)``): each key a
    non-empty scene id, listed once, holding a finite float K×8×3 array in a t0 rear-axle frame, one K for all."""
    path = Path(path)
    with _open_npz(path) as z:
        stat = _stat(path)
        sha = sha256_file(path)
        keys = list(z.files)
        if not keys:
            raise ArtifactError(f"{path}: holds no arrays; expected one K×8×3 array per scene id")
        seen: set[str] = set()
        k: int | None = None
        for key in progress(keys, desc="candidates", unit="scene"):
            if not key:
                raise ArtifactError(f"{path}: an array has an empty key; keys are scene ids")
            if key in seen:
                raise ArtifactError(f"{path}: key {key!r} appears twice")
            seen.add(key)
            arr = _candidate_array(z, path, key, k)
            k = arr.shape[0] if k is None else k
    assert k is not None
    return CandidateSets(path, sha, tuple(keys), k, stat)


# -- units --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Params:
    shard: ShardEntry
    shard_sha256: str
    vocab_path: Path
    mode: str
    ego: str = "log"


@dataclass(frozen=True)
class _CandidateParams:
    shard: ShardEntry
    shard_sha256: str
    rows: tuple[int, ...]  # rows of the shard that have a candidate set, in shard order
    candidates_rel: str  # their sets, (len(rows), K, 8, 3), written by the main process before the units run
    num_candidates: int
    mode: str
    ego: str


def check_shard_hash(shard: ShardEntry, want: str, out: Outputs) -> None:
    """The shard on disk is the one the shard manifest describes (catches any damaged or replaced byte); its hash
    is the one the runner computed for the unit key (input role ``shard``)."""
    if out.input_sha256["shard"] != want:
        raise ArtifactError(f"{shard.path}: content differs from the sha256 in its manifest (damaged or replaced "
                            "since convert; re-run convert)")


def with_ego(scenes: list[Scene], ego: str) -> list[Scene]:
    """The scenes as the labeler should see them under the ``ego`` choice (``log``: unchanged; ``pacifica``: every
    scene's ``ego_spec`` replaced by NAVSIM's Pacifica)."""
    if ego == "log":
        return scenes
    if ego == "pacifica":
        return [dataclasses.replace(s, ego_spec=PACIFICA) for s in scenes]
    raise ValueError(f"ego must be 'log' or 'pacifica', got {ego!r}")


def _label_paths(shard: ShardEntry) -> tuple[str, str, str]:
    """Relative paths of a shard's candidate labels, expert labels and (per-scene sets only) candidate poses."""
    stem = f"labels/{shard.split}/{shard.path.name.removesuffix('.tar')}"
    return f"{stem}.vocab.npy", f"{stem}.expert.npy", f"{stem}.candidates.npy"


def _write_labels(shard: ShardEntry, shard_sha256: str, out: Outputs, scenes: list[Scene], labels: np.ndarray,
                  expert: np.ndarray, ego: str) -> dict[str, Any]:
    """Write one shard's label files; the summary both kinds of unit record."""
    vocab_rel, expert_rel, _ = _label_paths(shard)
    atomic_save_npy(out.path(vocab_rel), labels.astype(np.float16))
    atomic_save_npy(out.path(expert_rel), expert.astype(np.float16))
    return {
        "shard": str(shard.path), "shard_sha256": shard_sha256, "split": shard.split,
        "vocab_file": vocab_rel, "expert_file": expert_rel, "num_scenes": len(scenes),
        "scene_ids": [s.obs.scene_id for s in scenes],
        "expert_pdms_mean": float(expert[:, LabelCol.PDMS].mean()) if len(scenes) else None,
        "ego": ego,
    }


def _label_one(p: _Params, out: Outputs) -> dict[str, Any]:
    check_shard_hash(p.shard, p.shard_sha256, out)
    traj = load_trajectories(p.vocab_path)
    scenes = with_ego(list(iter_shard(p.shard.path, p.shard.num_scenes, p.shard.scene_ids)), p.ego)
    vocab_labels, expert_labels = label_scenes(scenes, traj, p.mode)
    return _write_labels(p.shard, p.shard_sha256, out, scenes, vocab_labels, expert_labels, p.ego)


def _label_candidates_one(p: _CandidateParams, out: Outputs) -> dict[str, Any]:
    check_shard_hash(p.shard, p.shard_sha256, out)
    where = f"{out.out_dir / p.candidates_rel}"
    cands = np.asarray(open_label_array(out.out_dir / p.candidates_rel,
                                        (len(p.rows), p.num_candidates, CANDIDATE_POSES, 3), where,
                                        CANDIDATES_DTYPE))
    if not np.all(np.isfinite(cands)):
        raise ArtifactError(f"{where}: candidate poses contain NaN/inf")
    reader = ShardReader(p.shard.path, p.shard.num_scenes, p.shard.scene_ids)
    try:
        scenes = [reader.scene(r) for r in p.rows]
    finally:
        reader.close()
    for r, s in zip(p.rows, scenes):
        if s.obs.scene_id != p.shard.scene_ids[r]:
            raise ArtifactError(f"{reader.where(r)}: holds scene {s.obs.scene_id!r}, the shard manifest lists "
                                f"{p.shard.scene_ids[r]!r}")
    scenes = with_ego(scenes, p.ego)
    k, f = p.num_candidates, len(LabelCol)
    labels, expert = np.zeros((len(scenes), k, f), np.float32), np.zeros((len(scenes), f), np.float32)
    for i, scene in enumerate(scenes):  # the vocabulary path's labeler, one scene and its own set at a time
        lab, exp = label_scenes([scene], cands[i].astype(np.float64), p.mode)
        labels[i], expert[i] = lab[0], exp[0]
    summary = _write_labels(p.shard, p.shard_sha256, out, scenes, labels, expert, p.ego)
    return summary | {"candidates_file": p.candidates_rel, "candidates_sha256": out.input_sha256["candidates"],
                      "scenes_skipped": p.shard.num_scenes - len(p.rows)}


# -- the stage ----------------------------------------------------------------------------------------------------


def shard_hashes(shard_dir: Path) -> dict[str, str]:
    """``file`` → ``shard_sha256`` from a shard manifest (validated by :func:`list_shards` first)."""
    man = read_manifest(shard_dir, stage="convert")
    return {s["file"]: str(s.get("shard_sha256", "")) for s in man["shards"]}


def _shards(shard_dir: Path, split: str) -> tuple[list[ShardEntry], dict[str, str]]:
    shards = list_shards(shard_dir, split or None)
    if not shards:
        raise FileNotFoundError(f"{shard_dir}: no shards" + (f" of split {split!r}" if split else ""))
    return shards, shard_hashes(shard_dir)


def _unit_record(shard: ShardEntry) -> str:
    return f"labels/{shard.split}/{shard.path.name.removesuffix('.tar')}.done.json"


def _finish(out_dir: Path, shard_dir: Path, cfg: LabelStageConfig, result: StageResult, traj_path: Path,
            traj_sha: str, traj_shape: tuple[int, ...], num_shards: int, kind: str,
            counts_extra: dict[str, Any], extra: dict[str, Any]) -> tuple[dict[str, Any], float | None]:
    """The label manifest (both kinds): counts, the trajectory file's sha256 as ``vocab_sha256``, the shard table."""
    entries = result.summaries
    n_scenes = sum(e["num_scenes"] for e in entries)
    pdms = [e["expert_pdms_mean"] * e["num_scenes"] for e in entries if e["expert_pdms_mean"] is not None]
    k = int(traj_shape[0])
    counts = {"shards": num_shards, "shards_labelled": len(entries), "scenes": n_scenes, "candidates": k,
              "labels": n_scenes * (k + 1), "expert_pdms_mean": (sum(pdms) / n_scenes) if n_scenes else None}
    counts |= counts_extra
    src = read_manifest(shard_dir)
    write_stage_manifest(
        out_dir, "label", result, config=manifest_config(cfg),
        inputs={str(traj_path): traj_sha} | {e["shard"]: e["shard_sha256"] for e in entries}, counts=counts,
        extra={"label_format_version": LABEL_FORMAT_VERSION, "labeler_version": LABELER_VERSION,
               "columns": [c.name for c in LabelCol],
               "dtype": "float16", "candidates_kind": kind, "vocab": str(traj_path), "vocab_sha256": traj_sha,
               "vocab_shape": list(traj_shape), "shard_dir": str(shard_dir),
               "shard_manifest_counts": src.get("counts", {}), "shards": entries} | extra,
    )
    return counts, counts["expert_pdms_mean"]


def run_label(shard_dir: str | Path, vocab: str | Path, out_dir: str | Path, cfg: LabelStageConfig
              ) -> dict[str, Any]:
    """Label one trajectory set (a vocabulary, K×T×3 .npy) in every scene of ``shard_dir``; returns the manifest."""
    shard_dir, out_dir, vocab = Path(shard_dir), Path(out_dir), Path(vocab)
    traj = load_trajectories(vocab)  # validate before starting workers
    shards, hashes = _shards(shard_dir, cfg.split)
    vocab_sha = sha256_file(vocab)
    units = []
    for s in shards:
        rel = str(s.path.relative_to(shard_dir))
        units.append(Unit(name=str(s.path), record=_unit_record(s),
                          inputs=(("shard", str(s.path)), ("vocab", str(vocab))),
                          params=_Params(s, hashes[rel], vocab, cfg.mode, cfg.ego), key_extra={"split": s.split}))
    with stage_output(out_dir, "label"):
        result = run_stage("label", out_dir, units, _label_one, config={"mode": cfg.mode, "ego": cfg.ego,
                                                                      "labeler_version": LABELER_VERSION},
                           format_version=LABEL_FORMAT_VERSION, workers=cfg.workers, backend=cfg.backend,
                           force=cfg.force, unit_word="shard")
        counts, pdms = _finish(out_dir, shard_dir, cfg, result, vocab, vocab_sha, traj.shape, len(shards),
                               "vocabulary", {}, {})
    eprint(f"label: {counts['scenes']} scenes × {traj.shape[0]} candidates in {len(result.summaries)}/"
           f"{len(shards)} shards ({result.resumed} already done, {len(result.rejected)} rejected), expert mean PDMS "
           f"{pdms or float('nan'):.3f} -> {out_dir}")
    return read_manifest(out_dir)


def _save_if_changed(path: Path, arr: np.ndarray) -> None:
    """Write ``arr`` as .npy atomically unless the file already holds exactly these bytes (a rerun writes nothing)."""
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    data = buf.getvalue()
    try:
        if path.stat().st_size == len(data) and path.read_bytes() == data:
            return
    except OSError:
        pass
    atomic_write_bytes(path, data)


def _first(keys: Sequence[str], n: int = SHOW_UNMATCHED) -> str:
    return ", ".join(repr(k) for k in keys[:n]) + (", …" if len(keys) > n else "")


def run_label_candidates(shard_dir: str | Path, candidates: str | Path, out_dir: str | Path, cfg: LabelStageConfig
                         ) -> dict[str, Any]:
    """Label each scene's own candidate set (``candidates``: .npz, key = scene id, K×8×3 each) in the label layout of
    :func:`run_label`; scenes without a key are skipped and counted, keys without a scene reported. Returns the
    manifest."""
    shard_dir, out_dir, candidates = Path(shard_dir), Path(out_dir), Path(candidates)
    sets = load_candidate_sets(candidates)  # every array checked before anything is written
    shards, hashes = _shards(shard_dir, cfg.split)
    wanted = set(sets.keys)
    rows = [tuple(r for r, sid in enumerate(s.scene_ids) if sid in wanted) for s in shards]
    known = {sid for s in shards for sid in s.scene_ids}
    unmatched = [k for k in sets.keys if k not in known]
    matched = len(sets.keys) - len(unmatched)
    where = f"the shards of {shard_dir}" + (f" (split {cfg.split!r})" if cfg.split else "")
    if not matched:
        raise ArtifactError(f"{candidates}: none of its {len(sets.keys)} keys is a scene id of {where} (first: "
                            f"{_first(sets.keys)}); keys must be scene ids (NAVSIM scenes: the token)")
    if unmatched:
        eprint(f"label: {len(unmatched)} of {len(sets.keys)} keys of {candidates} match no scene of {where} "
               f"(first: {_first(unmatched)})")
    k = sets.num_candidates
    units = []
    with stage_output(out_dir, "label"):
        for s, r in zip(shards, rows):
            if not r:
                continue
            cand_rel = _label_paths(s)[2]
            _save_if_changed(inside(out_dir, cand_rel, "output path"),
                             sets.read([s.scene_ids[i] for i in r]))
            units.append(Unit(
                name=str(s.path), record=_unit_record(s),
                inputs=(("shard", str(s.path)), ("candidates", str(out_dir / cand_rel))),
                params=_CandidateParams(s, hashes[str(s.path.relative_to(shard_dir))], r, cand_rel, k, cfg.mode,
                                        cfg.ego),
                key_extra={"split": s.split, "scene_ids": [s.scene_ids[i] for i in r]}))
        sets.check_unchanged()
        result = run_stage("label", out_dir, units, _label_candidates_one,
                           config={"mode": cfg.mode, "ego": cfg.ego, "candidates_kind": "per_scene",
                                   "labeler_version": LABELER_VERSION},
                           format_version=LABEL_FORMAT_VERSION, workers=cfg.workers, backend=cfg.backend,
                           force=cfg.force, unit_word="shard")
        n_total = sum(s.num_scenes for s in shards)
        counts, pdms = _finish(
            out_dir, shard_dir, cfg, result, candidates, sets.sha256, (k, CANDIDATE_POSES, 3), len(shards),
            "per_scene",
            {"shards_without_candidates": sum(not r for r in rows), "scenes_with_candidates": sum(map(len, rows)),
             "scenes_without_candidates": n_total - sum(map(len, rows)), "candidate_keys": len(sets.keys),
             "candidate_keys_unmatched": len(unmatched)},
            {"candidates_dtype": np.dtype(CANDIDATES_DTYPE).name, "candidate_keys_unmatched_first": unmatched[:20]})
    eprint(f"label: {counts['scenes']} scenes × {k} own candidates in {len(result.summaries)}/{len(units)} shards "
           f"with candidate sets ({result.resumed} already done, {len(result.rejected)} rejected); "
           f"{counts['scenes_without_candidates']} scenes without a set skipped, {len(unmatched)} keys unmatched; "
           f"expert mean PDMS {pdms or float('nan'):.3f} -> {out_dir}")
    return read_manifest(out_dir)
