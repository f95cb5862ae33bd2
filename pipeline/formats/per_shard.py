"""What label and negatives directories share: a manifest listing, per shard, the scene ids and the sha256 of the
shard the artifact was computed on. One reader checks that envelope for both (:func:`read_per_shard_manifest`)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dawam_core.io import ArtifactError, inside
from dawam_core.manifest import read_manifest
from pipeline.pdm.labels import check_columns


def read_per_shard_manifest(directory: Path, *, stage: str, version_key: str, version: int,
                            error: type[ArtifactError]) -> tuple[dict[str, Any], str]:
    """The manifest of ``directory`` checked for its stage, format version and label columns; ``(manifest, where)``."""
    man = read_manifest(directory, stage=stage)
    where = str(directory / "manifest.json")
    if man.get(version_key) != version:
        raise error(f"{where}: {version_key} {man.get(version_key)} is not {version}; re-run {stage} with this "
                    "version of the toolkit")
    try:
        check_columns(man.get("columns", []), where)
    except ValueError as e:
        raise error(str(e)) from None
    return man, where


def shard_entries(man: dict[str, Any], where: str, directory: Path, file_keys: tuple[str, ...],
                  shard_sha256: dict[str, str] | None, error: type[ArtifactError], redo: str
                  ) -> Iterator[tuple[int, str, list[str], list[Path]]]:
    """``(index, at, scene ids, files)`` per shard entry: files inside ``directory``, scene ids unique across entries,
    and (given ``shard_sha256``: shard file name → sha256 from the shard manifest) computed on the current shards."""
    seen: set[str] = set()
    for si, e in enumerate(man.get("shards", [])):
        at = f"{where}: shards[{si}]"
        try:
            ids = [str(i) for i in e["scene_ids"]]
            files = [inside(directory, e[k], k) for k in file_keys]
        except (KeyError, TypeError, ArtifactError) as err:
            raise error(f"{at}: {err}") from None
        if shard_sha256 is not None:
            log = Path(e.get("shard", "")).name
            want = shard_sha256.get(log)
            if want is not None and e.get("shard_sha256") != want:
                raise error(f"{at}: computed on another version of {log} (shard_sha256 differs from the shard "
                            f"manifest); re-run {redo}")
        dup = seen.intersection(ids)
        if dup or len(set(ids)) != len(ids):
            raise error(f"{at}: scene id {sorted(dup)[0] if dup else ids[0]!r} is listed twice")
        seen.update(ids)
        yield si, at, ids, files
