"""``dawam-pipeline info``: what a stage output directory holds."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dawam_core.manifest import read_manifest


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} GB"


def describe(out_dir: str | Path) -> str:
    """A human-readable summary of a stage output directory (from its manifest)."""
    man: dict[str, Any] = read_manifest(out_dir)
    lines = [f"{out_dir}: stage '{man.get('stage')}', code {man.get('versions', {}).get('dawam', '?')}"]
    counts = man.get("counts", {})
    for k, v in counts.items():
        if isinstance(v, dict):
            inner = ", ".join(f"{a}={b}" for a, b in v.items())
            lines.append(f"  {k}: {inner or '-'}")
        elif k == "bytes":
            lines.append(f"  size: {_fmt_bytes(v)}")
        else:
            lines.append(f"  {k}: {v}")
    shards = man.get("shards")
    if shards:
        lines.append("")
        lines.append(f"  {'split':<8} {'log':<44} {'scenes':>6} {'size':>10}  skipped t0s")
        for s in shards:
            sk = ", ".join(f"{a}={b}" for a, b in s.get("skipped", {}).items()) or "-"
            log = str(s.get("log_id") or Path(str(s.get("shard", s.get("file", "?")))).name.removesuffix(".tar"))
            lines.append(f"  {s.get('split', '?'):<8} {log[:44]:<44} {s.get('num_scenes', 0):>6} "
                         f"{_fmt_bytes(s.get('shard_bytes', 0)):>10}  {sk}")
        total = sum(int(s.get("num_scenes", 0)) for s in shards)
        if total:
            per = sum(s.get("shard_bytes", 0) for s in shards) / total
            lines.append(f"  {total} scenes, {_fmt_bytes(per)} per scene")
    rejected = man.get("rejected") or []
    if rejected:
        lines.append("")
        lines.append(f"  rejected inputs ({len(rejected)}):")
        for r in rejected:
            lines.append(f"    {r['input']}: {r['reason']}")
    return "\n".join(lines)
