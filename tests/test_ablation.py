"""benchmarks/ablation.py: paired bootstrap intervals, the per-variant summary and its table/CSV/plot; the demo's
stratified validation/test split."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from dawam.demo import SCALES, stratified_holdout

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "ablation.py"


@pytest.fixture(scope="module")
def ablation():
    spec = importlib.util.spec_from_file_location("ablation_bench", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_paired_bootstrap(ablation):
    m, lo, hi = ablation.paired_bootstrap(np.full(50, 3.0))
    assert m == lo == hi == 3.0
    rng = np.random.default_rng(1)
    d = rng.normal(2.0, 5.0, size=400)
    m, lo, hi = ablation.paired_bootstrap(d, n_boot=4000)
    assert m == pytest.approx(d.mean())
    se = d.std(ddof=1) / np.sqrt(len(d))
    # the percentile interval of a mean is about mean ± 1.96 se
    assert lo == pytest.approx(m - 1.96 * se, abs=0.25 * se) and hi == pytest.approx(m + 1.96 * se, abs=0.25 * se)
    assert ablation.paired_bootstrap(d, n_boot=500, seed=3) == ablation.paired_bootstrap(d, n_boot=500, seed=3)
    with pytest.raises(ValueError):
        ablation.paired_bootstrap(np.array([]))


def _result(variant, seed, pdms, ids):
    mean = {c: 100.0 * float(np.mean(pdms)) for c in ablation_columns()}
    src = {"scene_ids": ids, "PDMS": list(map(float, pdms)), "mean": mean}
    return {"variant": variant, "seed": seed, "train_s": 1.0, "sources": {"test": {"argmax_s": src}}}


def ablation_columns():
    return ("NC", "DAC", "EP", "TTC", "C", "PDMS")


def test_summary_pairs_seeds_and_scenes(ablation, tmp_path):
    ids = [f"s{i}" for i in range(30)]
    rng = np.random.default_rng(0)
    base = {s: rng.uniform(0.3, 1.0, 30) for s in range(3)}
    results = {}
    for s in range(3):
        results[(ablation.REFERENCE, s)] = _result(ablation.REFERENCE, s, base[s], ids)
        # a variant exactly 0.1 PDMS (10 points) worse on every scene of every seed
        results[("no_future", s)] = _result("no_future", s, base[s] - 0.1, ids)
    results[("shared_global", 0)] = _result("shared_global", 0, base[0], ids)
    rows = {r["variant"]: r for r in ablation.summarise(results, n_boot=200)}
    nf = rows["no_future"]
    assert nf["seeds"] == 3 and nf["paired_seeds"] == 3 and nf["scenes"] == 30
    assert nf["dPDMS"] == pytest.approx(-10.0) and nf["dPDMS_lo"] == pytest.approx(-10.0)
    ref_means = [100 * base[s].mean() for s in range(3)]
    assert rows[ablation.REFERENCE]["PDMS_mean"] == pytest.approx(np.mean(ref_means))
    assert rows[ablation.REFERENCE]["PDMS_sd"] == pytest.approx(np.std(ref_means, ddof=1))
    assert "dPDMS" not in rows[ablation.REFERENCE]
    sg = rows["shared_global"]
    assert sg["seeds"] == 1 and np.isnan(sg["PDMS_sd"]) and sg["dPDMS"] == pytest.approx(0.0)
    md = ablation.markdown(list(rows.values()))
    assert "| no future | 3 |" in md and "-10.0 [-10.0, -10.0]" in md
    csv = ablation.csv_text(list(rows.values()))
    assert csv.splitlines()[0].startswith("source,rule,variant,seeds")
    assert len(csv.splitlines()) == 4
    # the report reads result.json files back, and writes every output
    for (v, s), r in results.items():
        p = tmp_path / "runs" / v / f"seed_{s}" / "result.json"
        p.parent.mkdir(parents=True)
        p.write_text(json.dumps(r))
    pytest.importorskip("matplotlib")
    ablation.write_report(tmp_path, n_boot=100)
    for name in ("ablation.md", "ablation.csv", "ablation.json", "ablation.png"):
        assert (tmp_path / name).stat().st_size > 0


def test_mismatched_scene_lists_are_refused(ablation):
    a = {"scene_ids": ["a", "b"], "PDMS": [1.0, 0.0]}
    b = {"scene_ids": ["a", "c"], "PDMS": [1.0, 0.0]}
    with pytest.raises(ValueError, match="different scene"):
        ablation._aligned(a, b)


def test_variants_cover_table3_and_the_candidate_sweep(ablation):
    assert set(ablation.TABLE3) == {"no_future", "shared_global", "current_latent", "action_conditioned_no_hn",
                                    "action_conditioned"}
    assert ablation.SWEEP["candidates_1"] == {"model.num_candidates": 1}
    assert ablation.SWEEP["candidates_8"] == {"model.num_candidates": 8}
    from dawam.recipes import tiny_cpu

    for name, keys in ablation.VARIANTS.items():  # every variant is a valid config of the tiny recipe
        keys = {k: v for k, v in keys.items() if not k.startswith("@")}  # the runner's own markers
        if ablation.depends_on(name):  # starts from another variant's checkpoint of the same seed
            assert ablation.depends_on(name) in ablation.VARIANTS
            keys["init_from"] = ""
        tiny_cpu(**keys)
    assert ablation.depends_on("stage2_hinge") == "action_conditioned" and not ablation.depends_on("paper_rule")
    assert tiny_cpu().model.num_candidates == 32


def test_stratified_holdout_one_log_of_every_type():
    types = ["a", "b", "c", "d"] * 5
    val, test = stratified_holdout(types, n_test=4, n_val=4)
    assert sorted(types[i] for i in test) == sorted(types[i] for i in val) == ["a", "b", "c", "d"]
    assert not set(val) & set(test)
    assert test == [16, 17, 18, 19] and val == [12, 13, 14, 15]  # the latest logs of each type
    train = [t for i, t in enumerate(types) if i not in val and i not in test]
    assert sorted(set(train)) == ["a", "b", "c", "d"] and len(train) == 12
    # uneven strata: a type with a single log keeps it for training while others can give
    val, test = stratified_holdout(["a", "a", "a", "b"], n_test=1, n_val=1)
    assert test == [2] and val == [1]
    # too few logs to keep one per type: the count is still filled
    val, test = stratified_holdout(["a", "b", "c", "d"], n_test=1, n_val=1)
    assert len(val) == len(test) == 1 and val != test
    with pytest.raises(ValueError):
        stratified_holdout(["a"], n_test=1, n_val=1)


def test_tiny_demo_splits_are_stratified_over_scenario_types():
    from pipeline.sources.synth import SCENARIOS, SynthConfig, scenario_for

    sc = SCALES["tiny"]
    cfg = SynthConfig(duration_s=sc.duration_s)
    kinds = [scenario_for(0, i, cfg) for i in range(sc.logs)]
    val, test = stratified_holdout(kinds, sc.test_logs, sc.val_logs)
    assert sorted(kinds[i] for i in test) == sorted(kinds[i] for i in val) == sorted(SCENARIOS)
    assert sc.val_max_scenes == 0  # validation sees every scene of every type, not the first few logs


def test_rule_differences_pair_the_same_models(ablation):
    ids = ["a", "b", "c", "d"]
    results = {}
    for s in range(2):
        r = _result(ablation.REFERENCE, s, [0.5, 0.6, 0.7, 0.8], ids)
        prior = dict(r["sources"]["test"]["argmax_s"], PDMS=[0.6, 0.7, 0.8, 0.9])
        r["sources"]["test"]["prior_w1"] = prior
        results[(ablation.REFERENCE, s)] = r
    (row,) = ablation.rule_differences(results, "argmax_s", "prior_w1", n_boot=100)
    assert row["seeds"] == 2 and row["diff"] == pytest.approx(-10.0) and row["hi"] == pytest.approx(-10.0)
