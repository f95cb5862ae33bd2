"""The paper's Table 3 controls and a subset of the Table 5 candidate-count sweep, over several seeds, with intervals.

    python benchmarks/ablation.py --demo-dir out/demo --seeds 5 [--steps 600] [--variants all] [--jobs auto]

``--demo-dir`` is the output of ``dawam demo`` (shards with train / val / test splits, vocabulary, labels,
negatives). Every (variant, seed) trains the tiny recipe from scratch with identical data, schedule and seed (only
the variant's keys differ), keeps the validation-best checkpoint, and is evaluated on the test split with both
selection rules: the paper's ``argmax ŝ`` (``plan_prior_weight = 0``) and the prior-weighted rule
(``ŝ + w log p_proposal``, ``--prior-weight``, default 1). With ``--av2`` (default ``../shared/data/av2`` when it
exists) the Argoverse 2 logs there are imported, cut and labelled once into ``OUT/av2/`` and every model is also
evaluated on them: a held-out source no run trains on, reported separately.

| variant | keys | paper |
|---|---|---|
| no_future | model.future = none | Table 3 |
| shared_global | model.future = shared_global | Table 3 |
| current_latent | model.future = current_latent | Table 3 |
| action_conditioned_no_hn | hard_negatives = off | Table 3 |
| action_conditioned (DA-WAM) | (the recipe: action-conditioned, hard negatives, N = 32, +ego +imi +reg) | Table 3 |
| candidates_1, candidates_8 | model.num_candidates = 1, 8 (DA-WAM has 32) | Table 5 |
| regularised | DA-WAM + 16 random vocabulary candidates, target smoothing 0.05, jitter 0.2, ego noise 1 | (ours) |
| rand_cand16, rand_cand32, smooth05, jitter02, egonoise1, unsafe_w4 | DA-WAM + one regulariser alone | (ours) |
| smooth05_egonoise1 | DA-WAM + target smoothing 0.05 + ego noise 1 (both in the tiny recipe now) | (ours) |
| no_smooth_noise | DA-WAM without them (the recipe before) | (ours) |
| scorer_plain, ego_add, imitation | the scorer without (the paper's inputs) / with only one of +ego, +imi | (ours) |
| paper_rule | DA-WAM with the checkpoint selected by argmax ŝ (plan_prior_weight = 0) | (ours) |
| pdm_utility (+ _paper_rule) | utility MLP as a residual on the predicted factors' PDM score | (ours) |
| scorer_prior (+ _paper_rule) | the utility head also sees the proposal log-probability (model.scorer_prior) | (ours) |
| scorer_depth2 | model.scorer_depth = 2 | (ours) |
| vocab_factors | per-entry factor heads on the proposal module, whole vocabulary (model.proposal_factors) | (ours) |
| weight_average (+ _paper_rule) | validation, checkpoints and planning on an EMA 0.99 of the weights | (ours) |
| stage2_hinge | DA-WAM's checkpoint, scorer-only fine-tuning: top-8 safe/unsafe hinge, unsafe L_score x 4 | authors |

Output (``OUT``, default ``DEMO_DIR/ablation``): ``runs/VARIANT/seed_S/`` (the run, and ``result.json`` with the
per-scene PDMS of every rule and source: a (variant, seed) with a ``result.json`` is done, an interrupted training
resumes from its last checkpoint), and ``ablation.md``, ``ablation.csv``, ``ablation.json``, ``ablation.png``: per
variant the mean ± sd over seeds of PDMS and its factors, and for each variant against DA-WAM the mean paired
difference with a 95 % bootstrap interval over test scenes (per scene, the variant's PDMS minus DA-WAM's of the same
seed, averaged over the seeds both have; scenes resampled with replacement). ``--report-only`` rewrites the tables
from the results there. "+ego": the ego token added to the scorer's action queries (``model.scorer_ego = add``);
"+imi": the scorer's imitation head (``model.scorer_imitation``); "+reg": target smoothing 0.05 and ego noise 1; the
tiny recipe has all three (docs/training.md).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

REFERENCE = "action_conditioned"
TABLE3: dict[str, dict[str, Any]] = {
    "no_future": {"model.future": "none"},
    "shared_global": {"model.future": "shared_global"},
    "current_latent": {"model.future": "current_latent"},
    "action_conditioned_no_hn": {"model.future": "action_conditioned", "hard_negatives": "off"},
    REFERENCE: {"model.future": "action_conditioned"},
}
SWEEP: dict[str, dict[str, Any]] = {
    "candidates_1": {"model.num_candidates": 1},
    "candidates_8": {"model.num_candidates": 8},
}
# Not in the paper: DA-WAM with the regularisers meant to make the paper's argmax ŝ rule generalise at tiny scale
# (docs/training.md, "Why argmax ŝ generalises poorly"): more of the labelled vocabulary as scored candidates, label
# smoothing, camera and ego-status augmentation.
REGULARISED: dict[str, dict[str, Any]] = {
    "regularised": {"augment.random_candidates": 16, "loss.target_smoothing": 0.05, "augment.frame_jitter": 0.2,
                    "augment.ego_noise": 1.0},
    # the same knobs one at a time (per-knob sweep), plus two more that act on the scorer only: twice the random
    # vocabulary candidates, and the authors' stage-2 L_score weight of unsafe candidates (argmax ŝ loses mostly
    # on NC and TTC, i.e. it picks unsafe proposals)
    "rand_cand16": {"augment.random_candidates": 16},
    "smooth05": {"loss.target_smoothing": 0.05},
    "jitter02": {"augment.frame_jitter": 0.2},
    "egonoise1": {"augment.ego_noise": 1.0},
    "rand_cand32": {"augment.random_candidates": 32},
    "unsafe_w4": {"loss.unsafe_score_weight": 4.0},
    # the pair of the two knobs that each raised argmax ŝ on validation without lowering the prior-weighted rule
    # (the tiny recipe has had both since they were measured on its scorer; these rows then equal DA-WAM, and
    # no_smooth_noise is the recipe without them)
    "smooth05_egonoise1": {"loss.target_smoothing": 0.05, "augment.ego_noise": 1.0},
    "no_smooth_noise": {"loss.target_smoothing": 0.0, "augment.ego_noise": 0.0},
}
# The tiny recipe's scorer has the ego token on its action queries and an imitation head (docs/training.md): without
# both (the scorer as the paper describes it), and each alone.
SCORER: dict[str, dict[str, Any]] = {
    "scorer_plain": {"model.scorer_ego": "token", "model.scorer_imitation": False},
    "ego_add": {"model.scorer_ego": "add", "model.scorer_imitation": False},
    "imitation": {"model.scorer_ego": "token", "model.scorer_imitation": True},
}
# Checkpoint selection by the paper's rule: identical training to DA-WAM (plan_prior_weight only changes how
# validation plans), but the validation-best checkpoint is the one argmax ŝ plans best with, so each rule is judged
# on the checkpoint it would pick itself.
SELECTION: dict[str, dict[str, Any]] = {
    "paper_rule": {"model.plan_prior_weight": 0.0},
}
# The utility head as a residual on the PDM score aggregated from the predicted factors (docs/training.md): argmax ŝ
# picks unsafe candidates the factor heads already flag; the aggregation vetoes them unless h_i argues otherwise.
UTILITY: dict[str, dict[str, Any]] = {
    "pdm_utility": {"model.scorer_utility": "pdm_residual"},
    "pdm_utility_paper_rule": {"model.scorer_utility": "pdm_residual", "model.plan_prior_weight": 0.0},
}
# The scorer's utility head also sees the candidate's proposal log-probability (model.scorer_prior): the prior the
# recipe adds with a fixed weight becomes an input whose weight the utility learns, so argmax ŝ can use it; and the
# scorer with twice the blocks (argmax ŝ underfits NC and DAC on its own training scenes).
PRIOR: dict[str, dict[str, Any]] = {
    "scorer_prior": {"model.scorer_prior": True},
    "scorer_prior_paper_rule": {"model.scorer_prior": True, "model.plan_prior_weight": 0.0},
    "scorer_depth2": {"model.scorer_depth": 2},
}
# The proposal module also predicts every vocabulary entry's factors and PDMS (model.proposal_factors, Hydra-MDP's
# per-metric heads), trained on the whole labelled vocabulary: argmax ŝ fails where the scene must be seen (a stopped
# lead car, a curve's road edge), and these heads put 256 entries' labels per scene, not 40, into the scene encoding
# and the context tokens the scorer shares.
VOCAB: dict[str, dict[str, Any]] = {
    "vocab_factors": {"model.proposal_factors": True},
}
# Validation, checkpoints and planning on an exponential moving average of the trained weights (Polyak averaging,
# optim.weight_average): argmax ŝ's seed-to-seed and checkpoint-to-checkpoint spread is about three times the
# prior-weighted rule's.
AVERAGE: dict[str, dict[str, Any]] = {
    "weight_average": {"optim.weight_average": 0.99},
    "weight_average_paper_rule": {"optim.weight_average": 0.99, "model.plan_prior_weight": 0.0},
}
# The authors' optional second stage (docs/training.md; their code, not the paper): from DA-WAM's validation-best
# checkpoint of the same seed ("@variant"), only the scorer is fine-tuned, with the safe-vs-unsafe hinge over the
# predicted top 8 (weight 0.1), unsafe candidates' L_score x 4 and no L_pred, at a tenth of the learning rate, for a
# quarter of the steps ("@steps_fraction"). It aims at argmax ŝ's failure: an unsafe candidate on top.
STAGE2: dict[str, dict[str, Any]] = {
    "stage2_hinge": {"init_from": f"@{REFERENCE}", "trainable": "scorer", "loss.rank_loss": "topk_hinge",
                     "loss.lambda_rank": 0.1, "loss.unsafe_score_weight": 4.0, "loss.lambda_pred": 0.0,
                     "optim.lr": 2e-4, "@steps_fraction": 0.25},
}
# run order: Table 3 first, then our own groups, then the candidate sweep; a variant that starts from another's
# checkpoint runs after every other unit
GROUPS: tuple[dict[str, dict[str, Any]], ...] = (TABLE3, REGULARISED, SCORER, SELECTION, UTILITY, PRIOR, VOCAB,
                                                 AVERAGE, SWEEP, STAGE2)
VARIANTS: dict[str, dict[str, Any]] = {k: v for group in GROUPS for k, v in group.items()}
LABELS = {
    "no_future": "no future", "shared_global": "shared global future", "current_latent": "current latent",
    "action_conditioned_no_hn": "action-conditioned, no hard negatives",
    REFERENCE: "action-conditioned + hard negatives (DA-WAM, N = 32)",
    "candidates_1": "DA-WAM, N = 1", "candidates_8": "DA-WAM, N = 8",
    "regularised": "DA-WAM + regularisers (16 random vocabulary candidates, smoothing 0.05, jitter, ego noise)",
    "rand_cand16": "DA-WAM + 16 random vocabulary candidates", "smooth05": "DA-WAM + target smoothing 0.05",
    "jitter02": "DA-WAM + frame jitter 0.2", "egonoise1": "DA-WAM + ego noise 1",
    "rand_cand32": "DA-WAM + 32 random vocabulary candidates", "unsafe_w4": "DA-WAM + unsafe L_score weight 4",
    "smooth05_egonoise1": "DA-WAM + target smoothing 0.05 + ego noise 1",
    "no_smooth_noise": "DA-WAM without target smoothing and ego noise",
    "scorer_plain": "DA-WAM, plain scorer (no ego token on its queries, no imitation head)",
    "ego_add": "DA-WAM, scorer with the ego token only", "imitation": "DA-WAM, scorer with the imitation head only",
    "paper_rule": "DA-WAM, checkpoint selected with argmax ŝ",
    "pdm_utility": "DA-WAM, utility = MLP residual on the factors' PDM score",
    "pdm_utility_paper_rule": "DA-WAM, PDM-residual utility, checkpoint selected with argmax ŝ",
    "stage2_hinge": "DA-WAM + the authors' scorer-only second stage (top-8 hinge, unsafe x4)",
    "scorer_prior": "DA-WAM, utility head sees the proposal log-probability",
    "scorer_prior_paper_rule": "DA-WAM, utility sees the proposal log-probability, checkpoint selected with argmax ŝ",
    "scorer_depth2": "DA-WAM, scorer with 2 blocks",
    "vocab_factors": "DA-WAM + per-entry factor heads on the proposal module (whole vocabulary)",
    "weight_average": "DA-WAM, weight average (EMA 0.99)",
    "weight_average_paper_rule": "DA-WAM, weight average, checkpoint selected with argmax ŝ",
}
COLUMNS = ("NC", "DAC", "EP", "TTC", "C", "PDMS")


# ---------------------------------------------------------------------------------------------- statistics
def paired_bootstrap(diff: np.ndarray, n_boot: int = 10000, seed: int = 0, level: float = 0.95
                     ) -> tuple[float, float, float]:
    """Mean of per-scene paired differences and its percentile bootstrap interval (scenes resampled)."""
    diff = np.asarray(diff, np.float64)
    if diff.ndim != 1 or len(diff) == 0:
        raise ValueError("paired_bootstrap needs a non-empty 1-D array of per-scene differences")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(diff), size=(n_boot, len(diff)))
    means = diff[idx].mean(axis=1)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [a, 1.0 - a])
    return float(diff.mean()), float(lo), float(hi)


def _variants(results: dict[tuple[str, int], dict[str, Any]]) -> list[str]:
    """The variants with results, in :data:`VARIANTS` order."""
    return [v for v in VARIANTS if any(k[0] == v for k in results)]


def _sources(results: dict[tuple[str, int], dict[str, Any]]) -> list[str]:
    """The evaluation sources of the results, test first."""
    return sorted({s for r in results.values() for s in r["sources"]}, key=lambda s: (s != "test", s))


def summarise(results: dict[tuple[str, int], dict[str, Any]], n_boot: int = 10000) -> list[dict[str, Any]]:
    """One row per (source, rule, variant): seeds, mean ± sd of every column over seeds, and the paired difference
    of PDMS against the reference variant with its bootstrap interval."""
    rows: list[dict[str, Any]] = []
    variants = _variants(results)
    for source in _sources(results):
        rules = sorted({rule for r in results.values() for rule in r["sources"].get(source, {})})
        for rule in rules:
            ref = {seed: r["sources"][source][rule] for (v, seed), r in results.items()
                   if v == REFERENCE and rule in r["sources"].get(source, {})}
            for v in variants:
                per_seed = {seed: r["sources"][source][rule] for (vv, seed), r in results.items()
                            if vv == v and rule in r["sources"].get(source, {})}
                if not per_seed:
                    continue
                seeds = sorted(per_seed)
                row: dict[str, Any] = {"source": source, "rule": rule, "variant": v, "seeds": len(seeds),
                                       "seed_list": " ".join(map(str, seeds)),
                                       "scenes": len(per_seed[seeds[0]]["scene_ids"])}
                for c in COLUMNS:
                    vals = np.array([per_seed[s]["mean"][c] for s in seeds])
                    row[f"{c}_mean"] = float(vals.mean())
                    row[f"{c}_sd"] = float(vals.std(ddof=1)) if len(vals) > 1 else float("nan")
                common = sorted(set(seeds) & set(ref))
                if v != REFERENCE and common:
                    d = np.mean([_aligned(per_seed[s], ref[s]) for s in common], axis=0)
                    m, lo, hi = paired_bootstrap(d, n_boot=n_boot)
                    row |= {"dPDMS": m, "dPDMS_lo": lo, "dPDMS_hi": hi, "paired_seeds": len(common)}
                rows.append(row)
    return rows


def rule_differences(results: dict[tuple[str, int], dict[str, Any]], rule_a: str, rule_b: str,
                     n_boot: int = 10000) -> list[dict[str, Any]]:
    """Per (source, variant): PDMS of selection rule ``rule_a`` minus ``rule_b`` on the same models (paired by seed
    and scene, averaged over seeds), with its bootstrap interval over scenes."""
    rows = []
    for source in _sources(results):
        for v in _variants(results):
            pairs = [(r["sources"][source][rule_a], r["sources"][source][rule_b]) for (vv, _), r in
                     sorted(results.items()) if vv == v and source in r["sources"]
                     and rule_a in r["sources"][source] and rule_b in r["sources"][source]]
            if not pairs:
                continue
            m, lo, hi = paired_bootstrap(np.mean([_aligned(a, b) for a, b in pairs], axis=0), n_boot=n_boot)
            rows.append({"source": source, "variant": v, "seeds": len(pairs), "diff": m, "lo": lo, "hi": hi})
    return rows


def _aligned(a: dict[str, Any], b: dict[str, Any]) -> np.ndarray:
    """Per-scene PDMS difference a - b (×100), scenes matched by id."""
    if a["scene_ids"] != b["scene_ids"]:
        raise ValueError("paired difference over different scene lists")
    return 100.0 * (np.asarray(a["PDMS"]) - np.asarray(b["PDMS"]))


def markdown(rows: list[dict[str, Any]]) -> str:
    out = io.StringIO()
    for (source, rule) in dict.fromkeys((r["source"], r["rule"]) for r in rows):
        sub = [r for r in rows if r["source"] == source and r["rule"] == rule]
        out.write(f"\n**{source}** ({sub[0]['scenes']} scenes), selection rule **{rule}**\n\n")
        out.write("| variant | seeds | PDMS | NC | DAC | EP | TTC | C | Δ PDMS vs DA-WAM [95 % CI] |\n")
        out.write("|---|---|---|---|---|---|---|---|---|\n")
        for r in sub:
            cells = [f"{r[f'{c}_mean']:.1f} ± {r[f'{c}_sd']:.1f}" for c in ("PDMS", "NC", "DAC", "EP", "TTC", "C")]
            delta = (f"{r['dPDMS']:+.1f} [{r['dPDMS_lo']:+.1f}, {r['dPDMS_hi']:+.1f}]" if "dPDMS" in r else "—")
            out.write(f"| {LABELS.get(r['variant'], r['variant'])} | {r['seeds']} | " + " | ".join(cells)
                      + f" | {delta} |\n")
    return out.getvalue()


def csv_text(rows: list[dict[str, Any]]) -> str:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in rows:
        w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(dict.fromkeys((r["source"], r["rule"]) for r in rows))
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(variants) + 2), 4.0))
    width = 0.8 / max(1, len(groups))
    for gi, g in enumerate(groups):
        sub = {r["variant"]: r for r in rows if (r["source"], r["rule"]) == g}
        xs = [i + gi * width for i, v in enumerate(variants) if v in sub]
        ys = [sub[v]["PDMS_mean"] for v in variants if v in sub]
        es = [np.nan_to_num(sub[v]["PDMS_sd"]) for v in variants if v in sub]
        ax.bar(xs, ys, width, yerr=es, capsize=3, label=f"{g[0]}, {g[1]}")
        for x, v in zip(xs, [v for v in variants if v in sub]):
            ax.plot([x] * len(sub[v].get("_per_seed", [])), sub[v].get("_per_seed", []), "k.", ms=3)
    ax.set_xticks([i + width * (len(groups) - 1) / 2 for i in range(len(variants))])
    ax.set_xticklabels([v.replace("_", "\n") for v in variants], fontsize=7)
    ax.set_ylabel("PDMS (mean ± sd over seeds)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- one unit
def _scene_pdms(model: Any, cfg: Any, vocab: np.ndarray, shards: Path, split: str | None,
                rules: dict[str, float]) -> dict[str, Any]:
    """Per rule: the per-scene PDMS (scene ids in split order) and the mean factors (×100)."""
    from dawam.evaluate import evaluate

    res = evaluate(model, shards, split, vocab, image_hw=cfg.model.image_hw, baselines=False,
                   selection_rules=rules)
    ids = [r["scene_id"] for r in res.rows]
    return {name: {"scene_ids": ids, "PDMS": [r[f"{name}.PDMS"] for r in res.rows], "mean": res.table[name]}
            for name in rules}


def depends_on(variant: str) -> str:
    """The variant whose checkpoint (same seed) ``variant`` starts from, or ""."""
    ref = str(VARIANTS[variant].get("init_from", ""))
    return ref[1:] if ref.startswith("@") else ""


def run_unit(variant: str, seed: int, a: dict[str, Any]) -> dict[str, Any]:
    """Train (or resume) one (variant, seed) and evaluate it; writes ``result.json``. Runs in a worker process."""
    import torch

    from dawam.recipes import tiny_cpu
    from dawam.run import load_run
    from dawam.trainer import Trainer, check_run_config
    from dawam_core.io import atomic_write_json

    d = Path(a["demo_dir"])
    run_dir = Path(a["out"]) / "runs" / variant / f"seed_{seed}"
    result = run_dir / "result.json"
    keys = dict(VARIANTS[variant])
    fraction = keys.pop("@steps_fraction", 1.0)
    ref = depends_on(variant)
    if ref:
        keys["init_from"] = str(Path(a["out"]) / "runs" / ref / f"seed_{seed}")
        if not (Path(keys["init_from"]) / "manifest.json").exists():
            raise RuntimeError(f"{variant} seed {seed}: starts from {ref} seed {seed}, which is not trained")
    sets = {"data.shards": str(d / "shards"), "data.vocab": a["vocab"], "data.labels": str(d / "labels"),
            "data.negatives": str(d / "negatives"), "out_dir": str(run_dir), "seed": seed,
            "optim.max_steps": max(1, round(a["steps"] * fraction)),
            "val_every": max(1, round(a["val_every"] * fraction)), "log_every": 50,
            "threads": a["threads"], "data.val_max_scenes": 0} | keys
    cfg = tiny_cpu(**sets)
    check_run_config(run_dir, cfg)  # a finished or interrupted run of another recipe is never reused
    if result.exists():
        return json.loads(result.read_text())
    torch.set_num_threads(a["threads"])
    from dawam import evaluate as ev
    from dawam.evaluate import selection_rules

    if ev.CONTEXT_CACHE is None:  # this worker process evaluates every run on the same scenes: build contexts once
        ev.CONTEXT_CACHE = {}
    t0 = time.perf_counter()
    if not (run_dir / "manifest.json").exists():
        Trainer(cfg, log=lambda *x, **k: None).fit(resume="latest")
    train_s = time.perf_counter() - t0
    model, cfg, vocab = load_run(run_dir, "best")
    best = json.loads((run_dir / "best.json").read_text())
    rules = selection_rules([0.0, a["prior_weight"]])
    sources = {"test": _scene_pdms(model, cfg, vocab, d / "shards", "test", rules),
               "val": _scene_pdms(model, cfg, vocab, d / "shards", "val", rules)}
    if a.get("av2_shards"):
        sources["av2"] = _scene_pdms(model, cfg, vocab, Path(a["av2_shards"]), None, rules)
    out = {"variant": variant, "seed": seed, "keys": VARIANTS[variant], "steps": sets["optim.max_steps"],
           "best": best, "train_s": round(train_s, 1), "eval_s": round(time.perf_counter() - t0 - train_s, 1),
           "sources": sources}
    atomic_write_json(result, out)
    return out


# ---------------------------------------------------------------------------------------------- av2 source
def prepare_av2(av2: Path, out: Path, vocab: str) -> Path | None:
    """Import, cut (0.5 s stride, as the demo) and label the AV2 logs once; returns the shard directory."""
    from pipeline.cli import main as pipe

    shards, labels = out / "shards", out / "labels"
    if not (labels / "manifest.json").exists():
        for argv in (["import-av2", str(av2), "--out", str(out / "logs")],
                     ["convert", str(out / "logs"), "--out", str(shards), "--split", "av2=*", "--stride-s", "0.5"],
                     ["label", str(shards), "--vocab", vocab, "--out", str(labels)]):
            rc = pipe(argv)
            if rc != 0:
                print(f"ablation: av2 step failed (exit {rc}): {' '.join(argv)}; no av2 source", file=sys.stderr)
                return None
    return shards


def _baselines(shards: Path, split: str | None, vocab: np.ndarray, labels: Path | None) -> dict[str, Any]:
    from dawam.evaluate import evaluate
    from pipeline.formats.labels import LabelTable

    table = LabelTable(labels) if labels and (labels / "manifest.json").exists() else None
    res = evaluate(None, shards, split, vocab, image_hw=(64, 128), label_table=table)
    return {"num_scenes": res.num_scenes, "table": res.table}


# ---------------------------------------------------------------------------------------------- main
def load_results(out: Path) -> dict[tuple[str, int], dict[str, Any]]:
    res = {}
    for p in sorted((out / "runs").glob("*/seed_*/result.json")):
        r = json.loads(p.read_text())
        res[(r["variant"], int(r["seed"]))] = r
    return res


def write_report(out: Path, n_boot: int = 10000, baselines: dict[str, Any] | None = None) -> str:
    from dawam_core.io import atomic_write_json, atomic_write_text

    results = load_results(out)
    if not results:
        raise SystemExit(f"ablation: no results under {out / 'runs'}")
    rows = summarise(results, n_boot=n_boot)
    base_path = out / "baselines.json"
    if baselines is None and base_path.exists():
        baselines = json.loads(base_path.read_text())
    md = markdown(rows)
    rules = sorted({rule for r in results.values() for src in r["sources"].values() for rule in src})
    if "argmax_s" in rules and len(rules) == 2:
        other = [r for r in rules if r != "argmax_s"][0]
        diffs = rule_differences(results, "argmax_s", other, n_boot)
        md += (f"\n**Selection rules on the same models**: PDMS of argmax_s minus {other} [95 % CI over scenes]\n\n"
               "| variant | seeds | " + " | ".join(dict.fromkeys(d["source"] for d in diffs)) + " |\n|---|---|"
               + "---|" * len(dict.fromkeys(d["source"] for d in diffs)) + "\n")
        for v in dict.fromkeys(d["variant"] for d in diffs):
            cells = {d["source"]: d for d in diffs if d["variant"] == v}
            md += (f"| {LABELS.get(v, v)} | {max(c['seeds'] for c in cells.values())} | "
                   + " | ".join(f"{c['diff']:+.1f} [{c['lo']:+.1f}, {c['hi']:+.1f}]" for c in cells.values())
                   + " |\n")
    if baselines:
        md += "\nBaselines on the same scenes (PDMS): " + "; ".join(
            f"{src}: " + ", ".join(f"{m} {t['PDMS']:.1f}" for m, t in b["table"].items())
            for src, b in baselines.items()) + "\n"
    atomic_write_text(out / "ablation.md", md)
    atomic_write_text(out / "ablation.csv", csv_text(rows))
    atomic_write_json(out / "ablation.json", {"rows": rows, "baselines": baselines or {},
                                              "train_s": {f"{v}/{s}": r["train_s"] for (v, s), r in
                                                          results.items()}})
    for r in rows:
        r["_per_seed"] = [results[(r["variant"], int(s))]["sources"][r["source"]][r["rule"]]["mean"]["PDMS"]
                          for s in r["seed_list"].split()]
    try:
        plot([r for r in rows if r["source"] == "test"], out / "ablation.png")
    except ImportError:
        print("ablation: matplotlib not installed, no plot", file=sys.stderr)
    return md


def default_jobs(threads: int) -> int:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // max(1, threads))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo-dir", type=Path, required=True, help="output directory of `dawam demo`")
    ap.add_argument("--out", type=Path, default=None, help="where the runs go (default DEMO_DIR/ablation)")
    ap.add_argument("--steps", type=int, default=600, help="training steps per run (the demo's tiny runs: 600)")
    ap.add_argument("--val-every", type=int, default=0, help="validation interval (default steps // 4, the demo's)")
    ap.add_argument("--seeds", type=int, default=5, help="seeds per variant: seed-start .. seed-start + N - 1")
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--variants", default="all", help=f"comma-separated from {list(VARIANTS)}, 'table3' or 'all'")
    ap.add_argument("--prior-weight", type=float, default=1.0, help="w of the prior-weighted selection rule")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per run")
    ap.add_argument("--jobs", type=int, default=0, help="runs in parallel processes (0 = cores // threads)")
    ap.add_argument("--av2", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared/data/av2",
                    help="Argoverse 2 log folder evaluated as a held-out source ('' or a missing folder: none)")
    ap.add_argument("--bootstrap", type=int, default=10000, help="bootstrap resamples")
    ap.add_argument("--report-only", action="store_true", help="only rewrite the tables from finished results")
    args = ap.parse_args(argv)

    d = args.demo_dir.resolve()
    out = (args.out or d / "ablation").resolve()
    if args.report_only:
        print(write_report(out, args.bootstrap))
        return
    vocabs = sorted((d / "bank").glob("vocab_*.npy"))
    if not vocabs:
        raise SystemExit(f"ablation: {d / 'bank'} holds no vocab_*.npy; --demo-dir must be a `dawam demo` output "
                         "(shards, bank, labels, negatives)")
    vocab = str(vocabs[0])
    if args.variants == "all":
        variants = list(VARIANTS)
    elif args.variants == "table3":
        variants = list(TABLE3)
    else:
        variants = args.variants.split(",")
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown variants {bad}; choose from {list(VARIANTS)}")
    variants = list(dict.fromkeys([depends_on(v) for v in variants if depends_on(v)] + variants))
    out.mkdir(parents=True, exist_ok=True)
    av2_shards = None
    if str(args.av2) not in ("", "."):
        if args.av2.is_dir():
            av2_shards = prepare_av2(args.av2, out / "av2", vocab)
        else:  # the default lies beside the checkout
            print(f"ablation: no Argoverse 2 logs at {args.av2}: no av2 source (--av2 DIR adds one, --av2 '' "
                  "silences this)", file=sys.stderr)
    from dawam_core.io import atomic_write_json

    base_path = out / "baselines.json"
    if not base_path.exists():
        from bank.io import load_vocab

        v = load_vocab(vocab)
        base = {"test": _baselines(d / "shards", "test", v, d / "labels"),
                "val": _baselines(d / "shards", "val", v, d / "labels")}
        if av2_shards is not None:
            base["av2"] = _baselines(av2_shards, None, v, out / "av2" / "labels")
        atomic_write_json(base_path, base)
    a = {"demo_dir": str(d), "out": str(out), "vocab": vocab, "steps": args.steps,
         "val_every": args.val_every or max(1, args.steps // 4), "threads": args.threads,
         "prior_weight": args.prior_weight, "av2_shards": str(av2_shards) if av2_shards else ""}
    # group by group (GROUPS), each seed-major: an interrupted sweep leaves the variants of a group with about the
    # same number of seeds
    seeds = range(args.seed_start, args.seed_start + args.seeds)
    units = [(v, s) for group in GROUPS for s in seeds for v in variants if v in group]
    jobs = args.jobs or default_jobs(args.threads)
    print(f"ablation: {len(units)} runs ({len(variants)} variants × {args.seeds} seeds), {jobs} parallel, "
          f"{args.threads} thread(s) each -> {out}", flush=True)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as ex:
        # two waves: the variants that start from another's checkpoint wait for every other unit
        for wave in ([u for u in units if not depends_on(u[0])], [u for u in units if depends_on(u[0])]):
            futs = {ex.submit(run_unit, v, s, a): (v, s) for v, s in wave}
            for f in as_completed(futs):
                v, s = futs[f]
                r = f.result()
                pd = {rule: r["sources"]["test"][rule]["mean"]["PDMS"] for rule in r["sources"]["test"]}
                print(f"{v:<26} seed {s}: test PDMS " + ", ".join(f"{k} {x:.1f}" for k, x in pd.items())
                      + f"  (train {r['train_s']:.0f} s, eval {r['eval_s']:.0f} s; {time.perf_counter() - t0:.0f} s "
                      "so far)", flush=True)
    print(write_report(out, args.bootstrap))


if __name__ == "__main__":
    main()
