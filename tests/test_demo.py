"""The main job end to end at CI scale: every stage's outputs and the report exist and agree."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dawam.cli import main as dawam_main
from dawam.demo import run_demo
from dawam.evaluate import METHODS


@pytest.mark.slow
def test_demo_ci_scale(tmp_path):
    out = tmp_path / "demo"
    res = run_demo(out, scale="ci", dawam_cli=dawam_main)
    man = {name: json.loads((out / name / "manifest.json").read_text())
           for name in ("logs", "shards", "bank", "labels", "negatives", "run")}
    conv = man["shards"]["counts"]
    assert man["logs"]["counts"]["logs"] == conv["logs"] == 4
    assert conv["logs_converted"] == 4 and conv["scenes"] > 0
    assert set(conv["scenes_by_split"]) == {"train", "val", "test"}
    # the bank holds every train expert (plus augmented copies); labels cover every scene of every split
    assert man["bank"]["counts"]["experts"] == conv["scenes_by_split"]["train"]
    assert man["labels"]["counts"]["scenes"] == conv["scenes"]
    vocab = np.load(out / "bank" / "vocab_48.npy")
    assert man["labels"]["counts"]["candidates"] == len(vocab) == 48
    assert man["negatives"]["counts"]["scenes"] == conv["scenes_by_split"]["train"]
    assert man["run"]["counts"]["steps"] == 12
    table = json.loads((out / "eval" / "table.json").read_text())
    assert set(table["table"]) == set(METHODS)
    assert table["num_scenes"] == conv["scenes_by_split"]["test"]
    for m in METHODS:
        assert set(table["table"][m]) == {"NC", "DAC", "EP", "TTC", "C", "PDMS"}
    assert table["table"]["expert"]["PDMS"] >= table["table"]["constant_velocity"]["PDMS"] - 1e-6
    assert table["table"]["oracle_vocab"]["PDMS"] >= table["table"]["dawam"]["PDMS"] - 1e-6
    html = (out / "report" / "index.html").read_text()
    for needle in ("Evaluation on the test split", "Training", "Planned vs expert", "Mined hard negatives"):
        assert needle in html
    assert (out / "inspect" / "index.html").exists()
    assert res["report"].endswith("index.html")
    # rerunning resumes: nothing is redone
    state = json.loads((out / "demo_state.json").read_text())
    assert len(state["done"]) == 8
    run_demo(out, scale="ci", dawam_cli=dawam_main)
    assert json.loads((out / "shards" / "manifest.json").read_text())["shards"] == man["shards"]["shards"]
