"""``dawam demo``: the whole mission on embedded synthetic data, resumable, ending in an HTML report.

Each step is the real CLI stage with its config written into ``DIR/configs/``; the demo only chains them (the
``dawam`` steps run through the ``main`` the caller passes in, ``dawam.cli.main``). Every
stage resumes by itself, and ``DIR/demo_state.json`` records finished steps, so rerunning after an interruption
continues where it stopped.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dawam_core.console import eprint
from dawam_core.io import atomic_write_json, atomic_write_text


@dataclass(frozen=True)
class DemoScale:
    logs: int
    duration_s: float
    val_logs: int
    test_logs: int
    vocab: int
    train_steps: int
    batch_size: int
    max_negatives: int
    image_wh: tuple[int, int]
    eval_scenes: int | None
    val_max_scenes: int = 0  # 0: validate on every scene of the (stratified) validation split


SCALES: dict[str, DemoScale] = {
    # ci: the smallest run that exercises every stage (the test suite runs it)
    "ci": DemoScale(logs=4, duration_s=10.0, val_logs=1, test_logs=1, vocab=48, train_steps=12, batch_size=4,
                    max_negatives=4, image_wh=(256, 128), eval_scenes=None),
    # tiny: 5 logs of each of the 8 synthetic scenario types; validation and test each hold one log of every type
    # (stratified_holdout), the 24 others train
    "tiny": DemoScale(logs=40, duration_s=20.0, val_logs=8, test_logs=8, vocab=256, train_steps=600,
                      batch_size=16, max_negatives=8, image_wh=(512, 256), eval_scenes=None),
    "small": DemoScale(logs=160, duration_s=20.0, val_logs=16, test_logs=16, vocab=1024, train_steps=4000,
                       batch_size=32, max_negatives=16, image_wh=(512, 256), eval_scenes=None),
}


def stratified_holdout(strata: list[str], n_test: int, n_val: int) -> tuple[list[int], list[int]]:
    """Pick held-out logs stratified over ``strata`` (one key per log, e.g. its scenario type, or
    ``"source/scenario"`` when logs come from several sources): returns (val indices, test indices).

    Test is filled first, then validation, each round-robin over the strata in order of first appearance, taking the
    *latest* not yet used log of a stratum. A stratum gives a log only while it keeps at least one log for training;
    only when that cannot fill the count (fewer logs than strata allow) do the remaining logs of any stratum go. So
    with ``k`` logs of every type and ``n_test = n_val = number of types``, test and validation each hold exactly
    one log of every type and training keeps ``k - 2`` of each.
    """
    if n_test < 0 or n_val < 0 or n_test + n_val > len(strata):
        raise ValueError(f"cannot hold out {n_test} test + {n_val} val logs of {len(strata)}")
    order: list[str] = []
    pool: dict[str, list[int]] = {}
    for i, s in enumerate(strata):
        if s not in pool:
            order.append(s)
            pool[s] = []
        pool[s].append(i)

    def take(n: int) -> list[int]:
        picked: list[int] = []
        for keep in (1, 0):  # first keep one training log per stratum, then not
            while len(picked) < n:
                grabbed = False
                for s in order:
                    if len(picked) < n and len(pool[s]) > keep:
                        picked.append(pool[s].pop())
                        grabbed = True
                if not grabbed:
                    break
        return sorted(picked)

    test = take(n_test)
    val = take(n_val)
    return val, test


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v))


def write_toml(path: Path, data: dict[str, Any]) -> Path:
    """A small TOML writer for flat keys plus one level of tables (what the stage configs need)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            lines += [f"{a} = {_toml_value(b)}" for a, b in v.items()]
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _run(argv: list[str], main: Callable[[list[str]], int]) -> None:
    eprint("$ " + " ".join(argv))
    rc = main(argv[1:])
    if rc != 0:
        raise RuntimeError(f"demo step failed (exit {rc}): {' '.join(argv)}")


def run_demo(out: str | Path, scale: str = "tiny", workers: int = 0, *,
             dawam_cli: Callable[[list[str]], int]) -> dict[str, Any]:
    """Run every step; ``dawam_cli`` is the ``dawam`` command's ``main`` (``dawam.cli.main``), passed in by the CLI
    so that this module does not import the CLI that imports it."""
    from pipeline.cli import main as pipe_main

    dawam_main = dawam_cli

    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; choose {sorted(SCALES)}")
    sc = SCALES[scale]
    out = Path(out).resolve()  # the written configs must work from any working directory
    cfg_dir = out / "configs"
    state_path = out / "demo_state.json"
    state: dict[str, Any] = json.loads(state_path.read_text()) if state_path.exists() else {}
    if state.get("scale") not in (None, scale):
        raise ValueError(f"{out} holds a demo at scale {state['scale']!r}; use another --out")
    state["scale"] = scale
    state.setdefault("seconds", {})
    w = ["--workers", str(workers)] if workers else []
    t_all = time.perf_counter()

    from pipeline.sources.synth import SynthConfig, scenario_for

    n = sc.logs
    synth_cfg = SynthConfig(duration_s=sc.duration_s, image_width=sc.image_wh[0], image_height=sc.image_wh[1])
    names = [f"synth_0_{i:04d}.mcap" for i in range(n)]
    kinds = [scenario_for(0, i, synth_cfg) for i in range(n)]
    val_i, test_i = stratified_holdout(kinds, sc.test_logs, sc.val_logs)
    val, test = [names[i] for i in val_i], [names[i] for i in test_i]
    state["splits"] = {"val": {names[i]: kinds[i] for i in val_i}, "test": {names[i]: kinds[i] for i in test_i}}
    vocab = out / "bank" / f"vocab_{sc.vocab}.npy"

    steps: list[tuple[str, list[str], Callable[[list[str]], int]]] = []
    write_toml(cfg_dir / "synth.toml", {"duration_s": sc.duration_s, "image_width": sc.image_wh[0],
                                        "image_height": sc.image_wh[1]})
    steps.append(("synth", ["dawam-pipeline", "synth", "--out", str(out / "logs"), "--logs", str(n), "--seed", "0",
                            "--config", str(cfg_dir / "synth.toml")] + w, pipe_main))
    write_toml(cfg_dir / "convert.toml", {"splits": [f"val={v}" for v in val] + [f"test={t}" for t in test],
                                          "scenes": {"stride_s": 0.5}})
    steps.append(("convert", ["dawam-pipeline", "convert", str(out / "logs"), "--out", str(out / "shards"),
                              "--config", str(cfg_dir / "convert.toml")] + w, pipe_main))
    write_toml(cfg_dir / "build_bank.toml", {"vocab_sizes": [sc.vocab], "split": "train", "mirrored": True,
                                             "lateral_offsets_m": [-1.5, 1.5], "longitudinal_scales": [0.7, 1.2]})
    steps.append(("build-bank", ["dawam-pipeline", "build-bank", str(out / "shards"), "--out", str(out / "bank"),
                                 "--config", str(cfg_dir / "build_bank.toml")], pipe_main))
    write_toml(cfg_dir / "label.toml", {"mode": "v1"})
    steps.append(("label", ["dawam-pipeline", "label", str(out / "shards"), "--vocab", str(vocab), "--out",
                            str(out / "labels"), "--config", str(cfg_dir / "label.toml")] + w, pipe_main))
    write_toml(cfg_dir / "mine.toml", {"eps_geo": 1.0, "max_per_scene": sc.max_negatives, "split": "train"})
    steps.append(("mine", ["dawam-pipeline", "mine", str(out / "shards"), "--bank", str(out / "bank"), "--out",
                           str(out / "negatives"), "--config", str(cfg_dir / "mine.toml")] + w, pipe_main))
    steps.append(("inspect", ["dawam-pipeline", "inspect", str(out / "negatives"), "--out", str(out / "inspect")],
                  pipe_main))
    write_toml(cfg_dir / "train.toml", {
        "out_dir": str(out / "run"), "val_every": max(1, sc.train_steps // 4),
        "data": {"shards": str(out / "shards"), "vocab": str(vocab), "labels": str(out / "labels"),
                 "negatives": str(out / "negatives"), "max_negatives": sc.max_negatives,
                 "val_max_scenes": sc.val_max_scenes},
        "optim": {"max_steps": sc.train_steps, "batch_size": sc.batch_size},
    })
    steps.append(("train", ["dawam", "train", "--recipe", "tiny", "--config", str(cfg_dir / "train.toml"),
                            "--resume"], dawam_main))
    ev = ["dawam", "eval", "--run", str(out / "run"), "--split", "test", "--out", str(out / "eval")]
    if sc.eval_scenes:
        ev += ["--max-scenes", str(sc.eval_scenes)]
    steps.append(("eval", ev, dawam_main))

    for name, argv, main in steps:
        if name in state.get("done", []):
            eprint(f"demo: {name} already done")
            continue
        t0 = time.perf_counter()
        _run(argv, main)
        state.setdefault("done", []).append(name)
        state["seconds"][name] = round(time.perf_counter() - t0, 1)
        atomic_write_json(state_path, state)
    from dawam.report import write_report

    t0 = time.perf_counter()
    report = write_report(out)
    state["seconds"]["report"] = round(time.perf_counter() - t0, 1)
    state["seconds_this_run"] = round(time.perf_counter() - t_all, 1)
    atomic_write_json(state_path, state)
    table = json.loads((out / "eval" / "table.json").read_text())
    from dawam.evaluate import METHODS, EvalResult

    ordered = {m: table["table"][m] for m in METHODS if m in table["table"]}
    print(EvalResult(table=ordered, num_scenes=table["num_scenes"]).format_table())
    print(f"demo: report -> {report}")
    return {"report": str(report), "table": table["table"], "seconds": state["seconds"]}
