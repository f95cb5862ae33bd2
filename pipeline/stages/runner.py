"""The one stage runner: every ``dawam-pipeline`` stage hands it a list of work units and a unit function.

What the runner owns, so that no stage reimplements it:

* **The unit key**: sha256 of the stage name, the stage's format version, the config fields that affect the unit's
  outputs, the content hash of each of the unit's input files, and any extra unit data (e.g. its split). A unit is
  skipped on a rerun only when its completion record holds the same key *and* every output the record lists still
  exists with the sha256 recorded for it; otherwise it is redone. ``force`` redoes every unit.
* **Outputs**: the unit function asks :meth:`Outputs.path` for each file it writes (the name is checked to stay inside
  ``--out``) and writes it atomically (``dawam_core.io``); the runner hashes them and writes the completion record
  ``<record>`` last, so a killed unit has no record and is redone.
* **The output directory** (:func:`stage_output`): an exclusive lock for the whole run, manifest included (a second
  writer gets an error naming the holder), and removal of temporary files a killed run left behind.
* **Workers**: serial, a process pool or Ray tasks (:mod:`pipeline.stages.parallel`); results in input order, so
  outputs do not depend on ``--workers``; pool workers die with the parent.
* **Results**: one shape for every stage (:class:`StageResult`): the good units' summaries in input order, the
  rejected inputs with one-line reasons, how many units were resumed. Stages write their manifest from it with
  :func:`write_stage_manifest` (canonical JSON, no wall-clock, so interrupted-and-resumed and uninterrupted runs
  write identical bytes).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dawam_core.console import eprint
from dawam_core.io import (
    ArtifactError,
    atomic_write_json,
    clean_stale_tmp,
    inside,
    locked_dir,
    sha256_file,
    sha256_json,
)
from dawam_core.manifest import write_manifest
from pipeline.stages.parallel import Backend, collect, map_units

RECORD_SUFFIX = ".done.json"


@dataclass(frozen=True)
class Unit:
    """One independent piece of a stage's work.

    Attributes:
        name: shown in messages and the manifest's ``rejected`` list (usually the input path).
        record: the completion record's path relative to the output directory (``…/<stem>.done.json``).
        inputs: ``(role, path)`` pairs whose *content* keys the unit.
        params: picklable stage data handed to the unit function.
        key_extra: JSON-able data that also keys the unit (e.g. the split a log is assigned to).
    """

    name: str
    record: str
    inputs: tuple[tuple[str, str], ...]
    params: Any
    key_extra: Any = None


class Outputs:
    """Where a unit function writes: :meth:`path` validates and registers each output's relative name.

    ``input_sha256`` holds the content hash of each of the unit's inputs (role → sha256), already computed for the
    unit key, and :meth:`sha256` hashes an output once for both the unit's summary and its completion record.
    """

    def __init__(self, out_dir: Path, input_sha256: dict[str, str] | None = None):
        self.out_dir = out_dir
        self.files: list[str] = []
        self.input_sha256: dict[str, str] = dict(input_sha256 or {})
        self._sha256: dict[str, str] = {}

    def sha256(self, rel: str) -> str:
        """sha256 of a written output (computed once; call it after the file is complete)."""
        if rel not in self._sha256:
            self._sha256[rel] = sha256_file(self.path(rel))
        return self._sha256[rel]

    def path(self, rel: str) -> Path:
        p = inside(self.out_dir, rel, "output path")
        if rel not in self.files:
            self.files.append(rel)
        return p


UnitFn = Callable[[Any, Outputs], dict[str, Any]]


@dataclass(frozen=True)
class _Job:
    fn: UnitFn
    unit: Unit
    out_dir: Path
    stage: str
    format_version: int
    config_sha256: str
    force: bool


# Inputs shared by many units (a NAVSIM map.gpkg of hundreds of MB read by every log of its city) are hashed once
# per stage run and process: the memo is keyed by the file's identity, size and change times, and is cleared when a
# stage run starts (pool workers live for one run).
_HASH_MEMO: dict[tuple[str, int, int, int, int, int], str] = {}


def _sha256_memo(path: str) -> str:
    st = os.stat(path)
    key = (os.path.realpath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    if key not in _HASH_MEMO:
        _HASH_MEMO[key] = sha256_file(path)
    return _HASH_MEMO[key]


def _input_hashes(unit: Unit, out_dir: Path) -> dict[str, dict[str, str]]:
    """role → path and sha256 of each input; inputs inside ``out_dir`` (an earlier unit's output) are recorded
    relative to it, so records do not depend on where the output directory lives."""
    out = {}
    root = out_dir.resolve()
    for role, path in unit.inputs:
        try:
            sha = _sha256_memo(path)
        except IsADirectoryError:
            raise ArtifactError(f"{path}: is a directory, expected a file ({role})") from None
        resolved = Path(path).resolve()
        shown = str(resolved.relative_to(root)) if resolved.is_relative_to(root) else str(path)
        out[role] = {"path": shown, "sha256": sha}
    return out


def unit_key(stage: str, format_version: int, config_sha256: str, inputs: dict[str, dict[str, str]],
             key_extra: Any) -> str:
    return sha256_json({"stage": stage, "format_version": format_version, "config_sha256": config_sha256,
                        "inputs": {role: v["sha256"] for role, v in inputs.items()}, "extra": key_extra})


def _record_is_current(path: Path, key: str, out_dir: Path) -> dict[str, Any] | None:
    """The record at ``path`` if it carries ``key`` and every output it lists is intact, else None."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None  # missing or damaged record: redo the unit
    if not isinstance(rec, dict) or rec.get("key") != key or not isinstance(rec.get("outputs"), dict):
        return None
    for rel, sha in rec["outputs"].items():
        try:
            if sha256_file(inside(out_dir, rel, "output path")) != sha:
                return None
        except (OSError, ArtifactError):
            return None
    return rec


def _execute(job: _Job) -> dict[str, Any]:
    unit = job.unit
    inputs = _input_hashes(unit, job.out_dir)
    key = unit_key(job.stage, job.format_version, job.config_sha256, inputs, unit.key_extra)
    record_path = inside(job.out_dir, unit.record, "record path")
    if not job.force:
        rec = _record_is_current(record_path, key, job.out_dir)
        if rec is not None:
            return {"summary": rec["summary"], "inputs": inputs, "resumed": True}
    outputs = Outputs(job.out_dir, {role: v["sha256"] for role, v in inputs.items()})
    summary = job.fn(unit.params, outputs)
    record = {
        "stage": job.stage, "format_version": job.format_version, "unit": unit.name, "key": key,
        "config_sha256": job.config_sha256, "inputs": inputs, "key_extra": unit.key_extra,
        "outputs": {rel: outputs.sha256(rel) for rel in sorted(outputs.files)},
        "summary": summary,
    }
    atomic_write_json(record_path, record)
    return {"summary": summary, "inputs": inputs, "resumed": False}


@dataclass(frozen=True)
class StageResult:
    """What every stage gets back: summaries of the good units (input order), rejected inputs, resumed count, and
    the content hash of every input of the good units (path → sha256, for the manifest's ``inputs``)."""

    summaries: list[dict[str, Any]]
    rejected: list[dict[str, str]]
    resumed: int
    total: int
    input_hashes: dict[str, str] = field(default_factory=dict)
    config_sha256: str = ""


@contextmanager
def stage_output(out_dir: str | Path, stage: str) -> Iterator[Path]:
    """Hold ``out_dir`` for one stage run: exclusive lock, stale temporary files removed. Everything a stage writes
    (units and manifest) happens inside this block."""
    with locked_dir(out_dir, f"dawam-pipeline {stage}") as d:
        stale = clean_stale_tmp(d)
        if stale:
            eprint(f"{stage}: removed {stale} temporary file(s) an interrupted run left in {d}")
        yield d


def run_stage(stage: str, out_dir: str | Path, units: Sequence[Unit], fn: UnitFn, *, config: dict[str, Any],
              format_version: int, workers: int = 0, backend: Backend | str | None = None, force: bool = False,
              unit_word: str = "unit") -> StageResult:
    """Run ``fn`` over ``units`` into ``out_dir`` (see the module docstring); call it inside :func:`stage_output`.
    ``config`` is the part of the stage config that affects outputs (it keys every unit)."""
    out_dir = Path(out_dir)
    names = [u.name for u in units]
    records = [u.record for u in units]
    if len(set(records)) != len(records):
        dup = sorted({r for r in records if records.count(r) > 1})
        raise ValueError(f"{stage}: several inputs would write the same outputs {dup}; input names must be unique")
    config_sha = sha256_json(config)
    _HASH_MEMO.clear()
    jobs = [_Job(fn, u, out_dir, stage, format_version, config_sha, force) for u in units]
    results = map_units(_execute, jobs, workers=workers, backend=(backend or None), desc=stage, unit=unit_word)
    values, rejected, resumed = collect(results, names, stage)
    hashes = {v["path"]: v["sha256"] for val in values for v in val["inputs"].values()}
    return StageResult(summaries=[v["summary"] for v in values], rejected=rejected, resumed=resumed,
                       total=len(units), input_hashes=hashes, config_sha256=config_sha)


def write_stage_manifest(out_dir: str | Path, stage: str, result: StageResult, *, config: dict[str, Any],
                         inputs: dict[str, str], counts: dict[str, Any], extra: dict[str, Any] | None = None) -> None:
    """The stage's ``manifest.json``, inside the same :func:`stage_output` block as :func:`run_stage`."""
    write_manifest(out_dir, stage=stage, config=config, inputs=inputs,
                   counts=counts | {"units": result.total, "units_failed": len(result.rejected)},
                   rejected=result.rejected, extra=extra)
