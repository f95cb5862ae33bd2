"""``dawam``: train, evaluate and run the DA-WAM planner; ``dawam demo`` runs the whole mission end to end.

Configs are TOML (``--config``) on top of a named recipe (``--recipe tiny|vitl``), with ``--set key=value``
overrides (dotted keys, e.g. ``--set optim.lr=1e-3 --set model.future=none``). Unknown keys are rejected.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from dawam.run import load_run
from dawam_core.cli import ArgumentParser, HelpFormatter, run_command
from dawam_core.config import ConfigError

__all__ = ["build_parser", "main"]


def _cmd_train(args: argparse.Namespace) -> int:
    from dawam.recipes import build_train_config
    from dawam.trainer import train

    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out}: exists and is not a directory")
    extra: dict[str, Any] = {}
    data = {k: str(v) for k, v in (("shards", args.shards), ("vocab", args.vocab), ("labels", args.labels),
                                   ("negatives", args.negatives)) if v is not None}
    if data:
        extra["data"] = data
    if args.out is not None:
        extra["out_dir"] = str(args.out)
    if args.max_steps is not None:
        extra["optim"] = {"max_steps": args.max_steps}
    cfg = build_train_config(args.recipe, args.config, args.set, extra)
    result = train(cfg, resume="latest" if args.resume else None)
    best = result["best_val_PDMS"]
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun only rank 0 reports
        print(f"train: finished at step {result['step']}, best validation PDMS "
              f"{f'{best:.2f}' if best is not None else 'n/a'} -> {cfg.out_dir}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from dawam.data import open_label_table
    from dawam.evaluate import evaluate, selection_rules
    from dawam_core.io import atomic_write_json, atomic_write_text, sha256_file

    rules = None
    if args.prior_weights is not None:
        try:
            rules = selection_rules(float(w) for w in args.prior_weights.split(","))
        except ValueError as e:
            raise ValueError(f"--prior-weights {args.prior_weights!r}: expected comma-separated finite weights "
                             f"(e.g. 0,1): {e}") from None
    model, cfg, vocab = load_run(args.run, args.checkpoint, args.device)
    shards = (args.shards or Path(cfg.data.shards)).resolve()
    label_table = None
    if cfg.data.labels and not args.no_label_table and shards == Path(cfg.data.shards).resolve():
        try:
            label_table = open_label_table(cfg.data.labels, shards, sha256_file(cfg.data.vocab))
        except FileNotFoundError:  # the label directory moved away: the oracle baseline is scored instead
            label_table = None
    res = evaluate(model, shards, args.split, vocab, image_hw=cfg.model.image_hw,
                   num_candidates=args.num_candidates, device=args.device, max_scenes=args.max_scenes,
                   label_table=label_table, selection_rules=rules)
    out = args.out or (Path(args.run) / f"eval_{args.split}")
    atomic_write_text(out / "per_scene.csv", res.csv_text())
    atomic_write_json(out / "table.json", {"table": res.table, "num_scenes": res.num_scenes,
                                           "plan_latency_ms": res.plan_latency_ms, "split": args.split,
                                           "shards": str(shards), "run": str(Path(args.run).resolve())})
    print(res.format_table())
    print(f"eval: per-scene CSV and table -> {out}")
    return 0


def _cmd_plan(args: argparse.Namespace) -> int:
    import torch

    from dawam.evaluate import batch_inputs
    from pipeline.formats.shard import SceneDataset

    shard_dir, _, idx = args.scene.rpartition(":")
    if not idx.isdigit():
        raise ValueError(f"--scene {args.scene!r}: expected SHARD_DIR:INDEX (or :INDEX for the run's shards)")
    model, cfg, _ = load_run(args.run, args.checkpoint, args.device)
    ds = SceneDataset(shard_dir or cfg.data.shards)
    i = int(idx)
    if i >= len(ds):
        raise IndexError(f"--scene {args.scene}: scene index {i} out of range (split has {len(ds)} scenes, "
                         f"0..{len(ds) - 1}, in {ds.shard_dir})")
    obs = ds.observation(i)
    inp = batch_inputs([obs], cfg.model.image_hw, cfg.model.camera_crop).to(args.device)
    model.plan(inp, k=args.num_candidates)  # warm-up
    t0 = time.perf_counter()
    reps = 5
    for _ in range(reps):
        out = model.plan(inp, k=args.num_candidates)
    latency = (time.perf_counter() - t0) / reps * 1000
    with torch.no_grad():
        cands = out.candidates[0].cpu().numpy().round(3).tolist()
        scores = out.scores[0].cpu().numpy().round(4).tolist()
        utility = out.utility[0].cpu().numpy().round(4).tolist()
        factors = out.factors[0].cpu().numpy().round(4).tolist()
    doc = {
        "scene_id": obs.scene_id, "chosen_index": int(out.index[0]),
        "trajectory": out.trajectory[0].cpu().numpy().round(3).tolist(),
        "candidates": [{"index": i,
                        "vocab_index": int(out.proposal_indices[0, i]) if out.proposal_indices is not None else None,
                        "utility": utility[i], "selection_score": scores[i],
                        "factors": dict(zip(cfg.model.factors, factors[i])), "poses": cands[i]}
                       for i in range(len(cands))],
        "latency_ms": round(latency, 2), "device": args.device,
    }
    print(json.dumps(doc, indent=1))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from dawam.demo import run_demo

    run_demo(args.out, scale=args.scale, workers=args.workers, dawam_cli=main)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from dawam.recipes import recipe_names

    ap = ArgumentParser(prog="dawam", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, text: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=text, description=text, formatter_class=HelpFormatter)

    p = add("train", "Train DA-WAM (also under torchrun for DDP). Config keys: see docs/cli.md or the recipes.")
    p.add_argument("--recipe", default="tiny", choices=recipe_names(), help="base recipe")
    p.add_argument("--config", type=Path, default=None, help="TOML config merged over the recipe")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (repeatable)")
    p.add_argument("--shards", type=Path, default=None, help="shard directory (data.shards)")
    p.add_argument("--vocab", type=Path, default=None, help="vocabulary .npy (data.vocab)")
    p.add_argument("--labels", type=Path, default=None, help="label directory of that vocabulary (data.labels)")
    p.add_argument("--negatives", type=Path, default=None, help="hard-negative directory (data.negatives)")
    p.add_argument("--out", type=Path, default=None, help="run directory (out_dir)")
    p.add_argument("--max-steps", type=int, default=None, help="optimiser steps (optim.max_steps)")
    p.add_argument("--resume", action="store_true", help="continue from the run directory's latest checkpoint")
    p.set_defaults(func=_cmd_train)

    p = add("eval", "Plan every scene of a split, score the plans with the PDM scorer, compare with baselines.")
    p.add_argument("--run", type=Path, required=True, help="run directory of `dawam train`")
    p.add_argument("--shards", type=Path, default=None, help="test shard directory (default: the run's shards)")
    p.add_argument("--split", default="test", help="split to evaluate")
    p.add_argument("--checkpoint", default="best", help="best | latest | STEP")
    p.add_argument("--num-candidates", type=int, default=None, help="candidates per scene (default: the model's)")
    p.add_argument("--max-scenes", type=int, default=None, help="evaluate only the first N scenes")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--out", type=Path, default=None, help="output folder (default RUN/eval_SPLIT)")
    p.add_argument("--no-label-table", action="store_true",
                   help="compute the oracle-vocabulary baseline by scoring instead of reading the label stage")
    p.add_argument("--prior-weights", default=None, metavar="W[,W...]",
                   help="compare selection rules on the same model: plan with argmax(s_hat + w log p_proposal) for "
                        "each w (0 = the paper's argmax s_hat), reported as argmax_s / prior_wW (default: the "
                        "model's plan_prior_weight only, reported as dawam)")
    p.set_defaults(func=_cmd_eval)

    p = add("plan", "Plan one scene: chosen trajectory, every candidate's factors and utility (JSON), latency.")
    p.add_argument("--run", type=Path, required=True, help="run directory")
    p.add_argument("--scene", required=True, help="SHARD_DIR:INDEX")
    p.add_argument("--checkpoint", default="best", help="best | latest | STEP")
    p.add_argument("--num-candidates", type=int, default=None, help="candidates (default: the model's)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.set_defaults(func=_cmd_plan)

    p = add("demo", "The whole mission on synthetic data: synth, convert, build-bank, label, mine, inspect, train, "
                    "eval, and an HTML report.")
    p.add_argument("--out", type=Path, required=True, help="output directory (rerun to resume)")
    p.add_argument("--scale", choices=["ci", "tiny", "small"], default="tiny", help="data and training size")
    p.add_argument("--workers", type=int, default=0, help="worker processes for the pipeline stages")
    p.set_defaults(func=_cmd_demo)
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_command("dawam", build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
