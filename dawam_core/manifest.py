"""``manifest.json``: what an output directory holds, made of what, by which code.

Manifests are canonical JSON without wall-clock times, so the same inputs and config give the same bytes whether a
run was interrupted and resumed or not. :func:`read_manifest` validates the envelope every manifest shares.
"""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path
from typing import Any

from dawam_core.io import ArtifactError, atomic_write_json, read_json

MANIFEST_NAME = "manifest.json"


def code_version() -> str:
    """Package version plus git commit when run from a checkout."""
    from importlib import metadata

    try:
        ver = metadata.version("dawam")
    except metadata.PackageNotFoundError:
        ver = "0+unknown"
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                             text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{ver}+g{sha}" if sha else ver


def versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version(), "dawam": code_version()}
    for pkg in ("numpy", "torch", "mcap", "python-fcl", "trimesh", "opencv-python-headless", "scipy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def write_manifest(out_dir: str | Path, *, stage: str, config: dict[str, Any], inputs: dict[str, str],
                   counts: dict[str, Any], rejected: list[dict[str, str]] | None = None,
                   extra: dict[str, Any] | None = None) -> Path:
    """Write ``out_dir/manifest.json`` atomically (canonical JSON).

    Args:
        inputs: input path → sha256 of its content.
        counts: numbers a user checks (scenes, shards, candidates, ...).
        rejected: ``[{"input": path, "reason": message}]`` for inputs that were skipped.
    """
    manifest = {
        "stage": stage,
        "config": config,
        "inputs": dict(sorted(inputs.items())),
        "counts": counts,
        "rejected": sorted(rejected or [], key=lambda r: (r.get("input", ""), r.get("reason", ""))),
        "versions": versions(),
    }
    if extra:
        manifest.update(extra)
    path = Path(out_dir) / MANIFEST_NAME
    atomic_write_json(path, manifest)
    return path


def read_manifest(out_dir: str | Path, stage: str | tuple[str, ...] | None = None) -> dict[str, Any]:
    """The manifest of a stage output directory, checked to be a JSON object (of ``stage`` when given)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ArtifactError(f"{out_dir}: expected a stage output directory, got a file")
    path = out_dir / MANIFEST_NAME
    if not path.exists():
        raise FileNotFoundError(f"{out_dir}: no {MANIFEST_NAME} (is this an output directory of a dawam stage?)")
    man = read_json(path, "manifest")
    if not isinstance(man, dict):
        raise ArtifactError(f"{path}: expected a JSON object, got {type(man).__name__}")
    if stage is not None:
        want = (stage,) if isinstance(stage, str) else stage
        if man.get("stage") not in want:
            raise ArtifactError(f"{path}: this is the output of {man.get('stage')!r}, expected "
                                f"{' or '.join(repr(s) for s in want)}")
    return man
