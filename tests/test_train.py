"""Trainer: a tiny run learns, resumes exactly, and checkpoints load; eval and plan run on the result."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dawam.checkpoint import load_checkpoint, resolve
from dawam.recipes import tiny_cpu
from dawam.run import load_run
from dawam.trainer import Trainer


@pytest.fixture(scope="module")
def data_dir(tiny_train_data):
    return tiny_train_data


def _cfg(data_dir, out, **kw):
    base = {"data.shards": str(data_dir / "shards"), "data.vocab": str(data_dir / "vocab.npy"),
            "data.labels": str(data_dir / "labels"),
            "data.val_max_scenes": 4, "out_dir": str(out), "log_every": 1, "optim.max_steps": 6,
            "optim.batch_size": 4, "optim.warmup_steps": 2, "model.num_candidates": 8, "threads": 1}
    base.update(kw)
    return tiny_cpu(**base)


def _losses(run, key="total"):
    return [json.loads(line)[key] for line in open(run / "metrics.jsonl") if '"kind": "train"' in line]


def test_resume_gives_identical_losses(data_dir, tmp_path):
    full = Trainer(_cfg(data_dir, tmp_path / "full"))
    full.fit()
    a = _losses(tmp_path / "full")
    part = Trainer(_cfg(data_dir, tmp_path / "part"))
    part.fit(stop_at_step=3)
    again = Trainer(_cfg(data_dir, tmp_path / "part"))
    assert again.resume()
    assert again.step == 3
    again.fit()
    b = _losses(tmp_path / "part")
    assert (tmp_path / "full" / "metrics.jsonl").read_bytes() == (tmp_path / "part" / "metrics.jsonl").read_bytes()
    assert len(a) == 6 and len(b) == 6
    np.testing.assert_allclose(a, b, rtol=0, atol=0)
    assert (tmp_path / "full" / "best.json").exists()
    assert (tmp_path / "full" / "manifest.json").exists()


def test_weight_average_is_what_validation_and_checkpoints_use_and_resumes_identically(data_dir, tmp_path):
    kw = {"optim.weight_average": 0.9, "val_every": 3}
    full = Trainer(_cfg(data_dir, tmp_path / "full", **kw))
    full.fit()
    # model.pt holds the average, optim.pt the weights as trained; they differ
    state, train_state, _ = load_checkpoint(resolve(tmp_path / "full", "latest"))
    name = "scorer.utility_head.0.weight"
    assert torch.equal(train_state["online_model"][name], full.model.state_dict()[name])
    assert torch.equal(state[name], full.averaged.state_dict()[name])
    assert not torch.allclose(state[name], train_state["online_model"][name])
    model, _, _ = load_run(tmp_path / "full", "latest")  # eval and plan load the average
    assert torch.equal(model.state_dict()[name], state[name])
    # an interrupted run resumes both copies: same metrics (validation scored the average), same average
    part = Trainer(_cfg(data_dir, tmp_path / "part", **kw))
    part.fit(stop_at_step=4)
    again = Trainer(_cfg(data_dir, tmp_path / "part", **kw))
    assert again.resume() and again.step == 4
    again.fit()
    assert (tmp_path / "full" / "metrics.jsonl").read_bytes() == (tmp_path / "part" / "metrics.jsonl").read_bytes()
    assert all(torch.equal(v, state[k]) for k, v in again.averaged.state_dict().items())
    # one more step: a <- d a + (1 - d) w with d = min(0.9, (1 + n) / (10 + n))
    before = full.averaged.state_dict()[name].clone()
    full.max_steps += 1
    full.fit()
    d = min(0.9, (1 + full.step) / (10 + full.step))
    torch.testing.assert_close(full.averaged.state_dict()[name], d * before + (1 - d) * full.model.state_dict()[name])
    with pytest.raises(ValueError, match="weight_average"):
        _cfg(data_dir, tmp_path / "bad", **{"optim.weight_average": 1.0})


def test_training_reduces_loss(data_dir, tmp_path):
    t = Trainer(_cfg(data_dir, tmp_path / "run", **{"optim.max_steps": 40, "log_every": 1}))
    t.fit()
    run = tmp_path / "run"
    planning = np.array(_losses(run, "factor")) + np.array(_losses(run, "score")) + np.array(_losses(run, "rank"))
    assert np.mean(planning[-5:]) < 0.75 * np.mean(planning[:5])
    assert np.mean(_losses(run, "proposal")[-5:]) < np.mean(_losses(run, "proposal")[:5])


def test_online_negatives_and_scorer_only_stage(data_dir, tmp_path):
    """Authors' options: negatives mined online from vocabulary labels; a scorer-only second stage."""
    import torch

    t = Trainer(_cfg(data_dir, tmp_path / "s1", negatives="online", **{"optim.max_steps": 2, "data.max_negatives": 4}))
    batch = next(iter(t._loader(t._epoch_batches(0))))
    from dawam.batch import ModelInput

    inp = ModelInput(frames=batch["frames"], ego_status=batch["ego_status"], command=batch["command"])
    _, targets, _ = t.forward_module(inp, batch)
    neg = targets.is_negative
    assert neg.any(), "the vocabulary holds laterally shifted copies, so some neighbours must be much worse"
    pdms = targets.labels[..., -1]
    n = t.model.cfg.num_candidates
    # every valid online negative is >= 0.2 PDMS below one of the anchors (at most the best anchor's PDMS - 0.2)
    assert torch.all(pdms[:, n:][neg[:, n:]] <= pdms[:, :n].max(dim=1).values.repeat_interleave(
        neg[:, n:].sum(1)) - 0.2 + 1e-6)
    t.fit()
    s2 = Trainer(_cfg(data_dir, tmp_path / "s2", trainable="scorer", init_from=str(tmp_path / "s1"),
                      **{"optim.max_steps": 2}))
    before = {k: v.clone() for k, v in s2.model.state_dict().items()}
    s2.fit()
    after = s2.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("scorer.") for k in changed)


def test_eval_and_plan_cli(data_dir, tmp_path, capsys):
    from dawam.cli import main as dawam_main

    run = tmp_path / "run"
    Trainer(_cfg(data_dir, run, **{"optim.max_steps": 2})).fit()
    assert dawam_main(["eval", "--run", str(run), "--split", "val", "--out", str(tmp_path / "ev")]) == 0
    text = capsys.readouterr().out
    for m in ("dawam", "constant_velocity", "expert", "oracle_vocab"):
        assert m in text
    table = json.loads((tmp_path / "ev" / "table.json").read_text())
    assert table["num_scenes"] == 4
    assert (tmp_path / "ev" / "per_scene.csv").read_text().count("\n") == 5
    # both selection rules on the same model, each its own row; the model's own rule (the tiny recipe's w = 1) is the
    # dawam row of a plain eval
    assert _cfg(data_dir, run).model.plan_prior_weight == 1.0
    assert dawam_main(["eval", "--run", str(run), "--split", "val", "--out", str(tmp_path / "ev2"),
                       "--prior-weights", "0,1"]) == 0
    rows = json.loads((tmp_path / "ev2" / "table.json").read_text())["table"]
    assert {"argmax_s", "prior_w1"} <= set(rows) and "dawam" not in rows
    assert rows["prior_w1"] == table["table"]["dawam"]
    capsys.readouterr()
    assert dawam_main(["eval", "--run", str(run), "--prior-weights", "x"]) == 2
    assert "--prior-weights 'x': expected comma-separated finite weights" in capsys.readouterr().err
    assert dawam_main(["plan", "--run", str(run), "--scene", f"{data_dir / 'shards'}:0"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["candidates"]) == 8 and 0 <= doc["chosen_index"] < 8
    assert len(doc["trajectory"]) == 8 and doc["latency_ms"] > 0
    assert set(doc["candidates"][0]["factors"]) == {"NC", "DAC", "EP", "TTC", "C"}


def test_augmentation_and_random_candidates(data_dir, tmp_path):
    """augment.*: identity when off; jitter/noise change the inputs reproducibly from the seeded torch RNG; random
    vocabulary candidates are scored with their own labels; a run with all of them resumes exactly."""
    import torch

    from dawam.batch import ModelInput
    from dawam.config import AugmentConfig
    from dawam.trainer import augment_input

    frames = torch.rand(3, 2, 3, 8, 16)
    inp = ModelInput(frames=frames, ego_status=torch.randn(3, 5), command=torch.zeros(3, dtype=torch.long))
    assert augment_input(inp, AugmentConfig()) is inp
    aug = AugmentConfig(frame_jitter=0.3, ego_noise=1.0)
    torch.manual_seed(0)
    a = augment_input(inp, aug)
    torch.manual_seed(0)
    b = augment_input(inp, aug)
    assert torch.equal(a.frames, b.frames) and torch.equal(a.ego_status, b.ego_status)
    assert not torch.equal(a.frames, inp.frames) and not torch.equal(a.ego_status, inp.ego_status)
    assert a.frames.min() >= 0 and a.frames.max() <= 1
    # both history frames of a sample get the same change (identical frames stay identical), samples differ
    same = ModelInput(frames=frames[:, :1].repeat(1, 2, 1, 1, 1), ego_status=inp.ego_status, command=inp.command)
    c = augment_input(same, aug).frames
    assert torch.equal(c[:, 0], c[:, 1])
    assert not torch.allclose(c[0, 0] - frames[0, 0], c[1, 0] - frames[1, 0])
    with pytest.raises(ValueError):
        AugmentConfig(frame_jitter=1.5)

    kw = {"augment.frame_jitter": 0.2, "augment.ego_noise": 1.0, "augment.random_candidates": 5,
          "loss.target_smoothing": 0.05}
    t = Trainer(_cfg(data_dir, tmp_path / "probe", **kw))
    batch = next(iter(t._loader(t._epoch_batches(0))))
    inp = ModelInput(frames=batch["frames"], ego_status=batch["ego_status"], command=batch["command"])
    _, targets, _ = t.forward_module(inp, batch)
    n = t.model.cfg.num_candidates
    assert targets.candidates.shape[1] == n + 5 + t.cfg.data.max_negatives  # proposals, random, negatives
    assert not targets.is_negative[:, : n + 5].any()
    # the extra candidates carry their own vocabulary entry's labels
    vocab = t.model.proposal.vocabulary
    for b in range(targets.candidates.shape[0]):
        for j in range(n, n + 5):
            k = int(((vocab - targets.candidates[b, j]).abs().flatten(1).sum(1)).argmin())
            assert torch.allclose(targets.labels[b, j], batch["vocab_labels"][b, k])
    full = Trainer(_cfg(data_dir, tmp_path / "full", **kw))
    full.fit()
    part = Trainer(_cfg(data_dir, tmp_path / "part", **kw))
    part.fit(stop_at_step=3)
    again = Trainer(_cfg(data_dir, tmp_path / "part", **kw))
    assert again.resume()
    again.fit()
    assert (tmp_path / "full" / "metrics.jsonl").read_bytes() == (tmp_path / "part" / "metrics.jsonl").read_bytes()


def test_eval_context_cache_and_selection_rules_match_plain_eval(data_dir, tmp_path):
    """evaluate(selection_rules=..., context_cache=...) gives per scene exactly what separate plain evaluations give,
    and a second call served from the cache is unchanged."""
    import dataclasses

    from dawam.evaluate import evaluate
    from dawam.run import load_run

    run = tmp_path / "run"
    Trainer(_cfg(data_dir, run, **{"optim.max_steps": 3})).fit()
    model, cfg, vocab = load_run(run, "best")
    plain = {}
    for name, w in (("paper", 0.0), ("prior", 1.0)):
        model.cfg = dataclasses.replace(cfg.model, plan_prior_weight=w)
        res = evaluate(model, data_dir / "shards", "val", vocab, image_hw=cfg.model.image_hw, baselines=False)
        plain[name] = [r["dawam.PDMS"] for r in res.rows]
    model.cfg = cfg.model
    cache: dict = {}
    for _ in range(2):
        res = evaluate(model, data_dir / "shards", "val", vocab, image_hw=cfg.model.image_hw, baselines=True,
                       selection_rules={"paper": 0.0, "prior": 1.0}, context_cache=cache)
        assert len(cache) == res.num_scenes == 4
        for name in ("paper", "prior"):
            assert [r[f"{name}.PDMS"] for r in res.rows] == plain[name]
        assert set(res.table) == {"paper", "prior", "constant_velocity", "expert", "oracle_vocab"}
    assert model.cfg is cfg.model  # the rules do not leak into the model's config


def test_resume_refuses_another_configuration(data_dir, tmp_path):
    from dawam_core.io import ArtifactError

    run = tmp_path / "run"
    Trainer(_cfg(data_dir, run, **{"optim.max_steps": 2})).fit()
    changed = Trainer(_cfg(data_dir, run, **{"optim.max_steps": 4, "loss.target_smoothing": 0.1}))
    with pytest.raises(ArtifactError, match=r"config\.json: the run was trained with another configuration "
                                            r"\(loss\.target_smoothing: 0\.05 -> 0\.1\)"):
        changed.resume()
    # training longer, logging differently or on other threads is a resume, not another run
    longer = Trainer(_cfg(data_dir, run, **{"optim.max_steps": 4, "log_every": 2, "threads": 2}))
    assert longer.resume() and longer.step == 2
    # a run from before a key existed was trained with that key's default: it resumes, and only a non-default
    # value of the new key is another configuration
    stored = json.loads((run / "config.json").read_text())
    del stored["model"]["scorer_utility"]
    (run / "config.json").write_text(json.dumps(stored))
    assert Trainer(_cfg(data_dir, run, **{"optim.max_steps": 4})).resume()
    with pytest.raises(ArtifactError, match=r"model\.scorer_utility: 'mlp' -> 'pdm_residual'"):
        Trainer(_cfg(data_dir, run, **{"optim.max_steps": 4, "model.scorer_utility": "pdm_residual"})).resume()
