"""``dawam-pipeline synth``: deterministic synthetic logs (MCAP, layout v1), one unit per log."""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any

from pipeline.sources.synth import SynthConfig, generate_log, scenario_for


def log_name(seed: int, index: int) -> str:
    return f"synth_{seed}_{index:04d}.mcap"


def _write_one(index: int, *, out_dir: str, seed: int, cfg: SynthConfig) -> dict[str, Any]:
    from dawam_core.io import sha256_file
    from pipeline.log import write_log

    path = Path(out_dir) / log_name(seed, index)
    if path.exists():  # written atomically, so an existing file is complete
        return {"file": path.name, "sha256": sha256_file(path), "skipped": True}
    log = generate_log(seed, index, cfg)
    write_log(log, path)
    return {"file": path.name, "sha256": sha256_file(path), "skipped": False, "frames": int(len(log.pose_time_ns)),
            "agents": int(len(set(log.agents.track_id.tolist()))), "scenario": log.map_name.removeprefix("synth_")}


def run_synth(out_dir: Path, num_logs: int, seed: int, cfg: SynthConfig, workers: int = 0) -> dict[str, Any]:
    """Write ``synth_{seed}_{i:04d}.mcap`` for ``i < num_logs`` into ``out_dir`` plus ``manifest.json``.

    Logs already present are skipped (resume); a log that fails is reported in the manifest and the others proceed.
    Returns the manifest's counts.
    """
    from dawam_core.config import to_dict
    from dawam_core.console import eprint
    from dawam_core.manifest import write_manifest
    from pipeline.stages.parallel import collect, map_units

    if num_logs < 0:
        raise ValueError(f"num_logs must be >= 0, got {num_logs}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fn = partial(_write_one, out_dir=str(out), seed=int(seed), cfg=cfg)
    indices = list(range(num_logs))
    results = map_units(fn, indices, workers=workers, desc="synth", unit="log")
    ok, rejected, _ = collect(results, [log_name(seed, i) for i in indices], "synth")
    scenarios: dict[str, int] = {}
    for i in indices:
        s = scenario_for(seed, i, cfg)
        scenarios[s] = scenarios.get(s, 0) + 1
    counts = {"logs": len(ok), "written": sum(not v["skipped"] for v in ok), "skipped": sum(v["skipped"] for v in ok),
              "failed": len(rejected), "scenarios": dict(sorted(scenarios.items()))}
    write_manifest(out, stage="synth", config={**to_dict(cfg), "seed": int(seed), "num_logs": int(num_logs)},
                   inputs={}, counts=counts, rejected=rejected,
                   extra={"outputs": {v["file"]: v["sha256"] for v in ok}})
    eprint(f"synth: {counts['logs']} logs in {out} ({counts['written']} written, {counts['skipped']} already there, "
           f"{counts['failed']} failed)")
    return counts
