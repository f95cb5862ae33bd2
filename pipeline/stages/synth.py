"""``dawam-pipeline synth``: deterministic synthetic logs (MCAP, layout v1), one runner unit per log.

A log is keyed by the generator config, the seed and its index, so a rerun with a changed config rewrites every log
and a deleted or altered log is written again.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dawam_core.config import to_dict
from dawam_core.console import eprint
from dawam_core.manifest import read_manifest
from pipeline.sources.synth import SynthConfig, generate_log, scenario_for
from pipeline.stages.runner import Outputs, Unit, run_stage, stage_output, write_stage_manifest

SYNTH_FORMAT_VERSION = 1


def log_name(seed: int, index: int) -> str:
    return f"synth_{seed}_{index:04d}.mcap"


@dataclass(frozen=True)
class _Params:
    index: int
    seed: int
    cfg: SynthConfig


def _write_one(p: _Params, out: Outputs) -> dict[str, Any]:
    from pipeline.log import write_log

    name = log_name(p.seed, p.index)
    log = generate_log(p.seed, p.index, p.cfg)
    write_log(log, out.path(name))
    return {"file": name, "sha256": out.sha256(name), "frames": int(len(log.pose_time_ns)),
            "agents": int(len(set(log.agents.track_id.tolist()))),
            "scenario": log.map_name.removeprefix("synth_")}


def run_synth(out_dir: Path, num_logs: int, seed: int, cfg: SynthConfig, workers: int = 0,
              force: bool = False) -> dict[str, Any]:
    """Write ``synth_{seed}_{i:04d}.mcap`` for ``i < num_logs`` into ``out_dir`` plus ``manifest.json``; returns the
    manifest. A log that fails is reported and the others proceed."""
    if num_logs < 0:
        raise ValueError(f"num_logs must be >= 0, got {num_logs}")
    out = Path(out_dir)
    units = [Unit(name=log_name(seed, i), record=log_name(seed, i).removesuffix(".mcap") + ".done.json", inputs=(),
                  params=_Params(i, int(seed), cfg), key_extra={"seed": int(seed), "index": i})
             for i in range(num_logs)]
    with stage_output(out, "synth"):
        result = run_stage("synth", out, units, _write_one, config=to_dict(cfg), format_version=SYNTH_FORMAT_VERSION,
                           workers=workers, force=force, unit_word="log")
        scenarios: dict[str, int] = {}
        for i in range(num_logs):
            s = scenario_for(seed, i, cfg)
            scenarios[s] = scenarios.get(s, 0) + 1
        ok = result.summaries
        counts = {"logs": len(ok), "failed": len(result.rejected), "scenarios": dict(sorted(scenarios.items()))}
        write_stage_manifest(out, "synth", result, config={**to_dict(cfg), "seed": int(seed), "num_logs": num_logs},
                             inputs={}, counts=counts,
                             extra={"outputs": {v["file"]: v["sha256"] for v in ok}})
    eprint(f"synth: {counts['logs']} logs in {out} ({len(ok) - result.resumed} written, {result.resumed} already "
           f"there, "
           f"{counts['failed']} failed)")
    return read_manifest(out)
