"""The paper's Table 3 controls, matched: identical data, seed and schedule; only one config key differs per row.

    python benchmarks/ablation.py --demo-dir out/demo [--steps 400] [--rows all]

``--demo-dir`` is the output of ``dawam demo`` (shards, vocabulary, labels, negatives). Each row trains the tiny
recipe from scratch and is evaluated on the test split with the PDM scorer. Rows:

| row | future | hard negatives |
|---|---|---|
| no_future | none | on |
| shared_global | shared_global | on |
| current_latent | current_latent | on |
| action_conditioned_no_hn | action_conditioned | off |
| action_conditioned (DA-WAM) | action_conditioned | on |
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

ROWS = {
    "no_future": {"model.future": "none"},
    "shared_global": {"model.future": "shared_global"},
    "current_latent": {"model.future": "current_latent"},
    "action_conditioned_no_hn": {"model.future": "action_conditioned", "hard_negatives": "off"},
    "action_conditioned": {"model.future": "action_conditioned"},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo-dir", type=Path, required=True, help="output directory of `dawam demo`")
    ap.add_argument("--out", type=Path, default=None, help="where the runs go (default DEMO_DIR/ablation)")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rows", default="all", help="comma-separated row names or 'all'")
    ap.add_argument("--threads", type=int, default=2, help="torch threads per run")
    args = ap.parse_args()

    from dawam.evaluate import evaluate
    from dawam.recipes import tiny_cpu
    from dawam.trainer import Trainer
    from pipeline.formats.labels import LabelTable

    d = args.demo_dir
    vocab = sorted((d / "bank").glob("vocab_*.npy"))[0]
    out = args.out or d / "ablation"
    rows = list(ROWS) if args.rows == "all" else args.rows.split(",")
    table = {}
    labels = LabelTable(d / "labels")
    for name in rows:
        sets = {"data.shards": str(d / "shards"), "data.vocab": str(vocab), "data.labels": str(d / "labels"),
                "data.negatives": str(d / "negatives"), "out_dir": str(out / name), "seed": args.seed,
                "optim.max_steps": args.steps, "val_every": max(1, args.steps // 4), "log_every": 50,
                "threads": args.threads}
        sets.update(ROWS[name])
        t0 = time.perf_counter()
        trainer = Trainer(tiny_cpu(**sets), log=lambda *a: None)
        trainer.fit()
        from dawam.run import load_run

        model, cfg, v = load_run(out / name, "best")
        train_s = time.perf_counter() - t0
        # the recipe's selection rule, and the paper's pure argmax s_hat (plan_prior_weight = 0)
        for w in sorted({cfg.model.plan_prior_weight, 0.0}, reverse=True):
            model.cfg = dataclasses.replace(cfg.model, plan_prior_weight=w)
            res = evaluate(model, d / "shards", "test", v, image_hw=cfg.model.image_hw, label_table=labels,
                           baselines=False)
            key = name if w == cfg.model.plan_prior_weight else f"{name} (argmax s_hat)"
            table[key] = res.table["dawam"] | {"train_s": train_s}
            print(f"{key:<40} PDMS {table[key]['PDMS']:.1f}  (trained in {train_s:.0f} s)", flush=True)
    from pipeline.pdm.labels import REPORT_COLUMNS

    print(f"\n{'variant':<40}" + "".join(f"{c:>8}" for c in REPORT_COLUMNS))
    for name, vals in table.items():
        print(f"{name:<40}" + "".join(f"{vals[c]:>8.1f}" for c in REPORT_COLUMNS))
    (out / "ablation.json").write_text(json.dumps(table, indent=2))


if __name__ == "__main__":
    main()
