"""Closed-form evaluation as NAVSIM does it (non-reactive): plan each scene, score the plan with the label stage's
PDM scorer, and compare with baselines on the same scenes: constant velocity, the expert (upper bound) and the
oracle-best vocabulary entry."""

from __future__ import annotations

import csv
import io
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dawam.batch import ModelInput
from dawam.features import CameraCrop, observation_features
from pipeline.formats.shard import SceneDataset
from pipeline.pdm.labels import REPORT_COLUMNS, LabelCol
from pipeline.types import FUTURE_DT_S, FUTURE_POSES, EgoStatusCol, Observation

METHODS = ("dawam", "constant_velocity", "expert", "oracle_vocab")

# Opt-in process-wide cache of per-scene PDM contexts (``{(shard dir, scene id, mode): SceneContext}``) for
# :func:`evaluate` calls that pass no ``context_cache``; None = off. A context depends only on the scene (map grid,
# agents, and PDM-Closed's EP reference where the shard does not store it), so a process that evaluates many models on
# the same scenes (benchmarks/ablation.py) sets it to ``{}``. Scores are unchanged (tests/test_train.py).
CONTEXT_CACHE: dict[tuple[str, str, str], Any] | None = None


def constant_velocity_trajectory(obs: Observation) -> np.ndarray:
    """NAVSIM's constant-velocity baseline: straight ahead at the t0 speed, (8, 3) in the t0 rear-axle frame."""
    v = float(np.hypot(obs.ego_status[EgoStatusCol.VX], obs.ego_status[EgoStatusCol.VY]))
    t = FUTURE_DT_S * np.arange(1, FUTURE_POSES + 1)
    return np.stack([v * t, np.zeros_like(t), np.zeros_like(t)], -1)


def batch_inputs(observations: list[Observation], image_hw: tuple[int, int], camera_crop: CameraCrop = "auto"
                 ) -> ModelInput:
    feats = [observation_features(o, image_hw, camera_crop) for o in observations]
    return ModelInput(frames=torch.stack([f["frames"] for f in feats]),
                      ego_status=torch.stack([f["ego_status"] for f in feats]),
                      command=torch.stack([f["command"] for f in feats]))


@dataclass
class EvalResult:
    """Per-method mean factors (×100) and per-scene rows."""

    table: dict[str, dict[str, float]]
    rows: list[dict[str, Any]] = field(default_factory=list)
    num_scenes: int = 0
    plan_latency_ms: float = 0.0

    def format_table(self) -> str:
        head = f"{'method':<20}" + "".join(f"{c:>8}" for c in REPORT_COLUMNS)
        lines = [head, "-" * len(head)]
        for m, vals in self.table.items():
            lines.append(f"{m:<20}" + "".join(f"{vals[c]:>8.1f}" for c in REPORT_COLUMNS))
        lines.append(f"({self.num_scenes} scenes; factors and PDMS ×100, mean over scenes)")
        return "\n".join(lines)

    def csv_text(self) -> str:
        buf = io.StringIO()
        if self.rows:
            w = csv.DictWriter(buf, fieldnames=list(self.rows[0].keys()))
            w.writeheader()
            w.writerows(self.rows)
        return buf.getvalue()


def selection_rules(prior_weights) -> dict[str, float]:
    """``{name: w}`` for :func:`evaluate`'s ``selection_rules``: ``argmax_s`` for w = 0 (the paper's rule), else
    ``prior_w<w>``."""
    rules: dict[str, float] = {}
    for w in prior_weights:
        w = float(w)
        if not np.isfinite(w):
            raise ValueError(f"selection rule weight {w} is not finite")
        rules["argmax_s" if w == 0 else f"prior_w{w:g}"] = w
    if not rules:
        raise ValueError("no selection rule weights given")
    return rules


@torch.no_grad()
def evaluate(model: torch.nn.Module | None, shard_dir: str | Path, split: str | None, vocab: np.ndarray, *,
             image_hw: tuple[int, int], num_candidates: int | None = None, batch_size: int = 16,
             device: str = "cpu", max_scenes: int | None = None, label_table: Any = None, mode: str = "v1",
             baselines: bool = True, camera_crop: CameraCrop | None = None,
             selection_rules: dict[str, float] | None = None,
             context_cache: dict[tuple[str, str, str], Any] | None = None) -> EvalResult:
    """Plan and score every scene of ``split`` (or the first ``max_scenes``). ``camera_crop`` defaults to the
    model's ``cfg.camera_crop`` (``"auto"`` without a model).

    ``selection_rules`` ``{name: w}`` picks every scene's plan once per rule, ``argmax ŝ + w log p_proposal`` (w = 0:
    the paper's rule), each reported as its own method ``name`` instead of ``"dawam"``; the model runs, the frames are
    decoded and each scene's PDM context is built once for all of them. ``context_cache`` (else
    :data:`CONTEXT_CACHE`) keeps the contexts for later calls on the same scenes."""
    from pipeline.pdm import build_context, score

    if camera_crop is None:
        camera_crop = getattr(getattr(model, "cfg", None), "camera_crop", "auto")
    cache = context_cache if context_cache is not None else CONTEXT_CACHE
    ds = SceneDataset(shard_dir, split)
    shard_key = str(Path(shard_dir).resolve())  # contexts are cached per (shard directory, scene, mode)
    n = len(ds) if max_scenes is None else min(len(ds), max_scenes)
    if n == 0:
        raise ValueError(f"{shard_dir}: no scenes in split {split!r}")
    rules: dict[str, float | None] = {"dawam": None}
    if selection_rules:
        rules = dict(selection_rules)
    methods = tuple(rules) if model is not None else ()
    if baselines:
        methods += METHODS[1:]
    sums = {m: np.zeros(len(REPORT_COLUMNS)) for m in methods}
    rows: list[dict[str, Any]] = []
    plan_time, plan_count = 0.0, 0
    vocab64 = np.asarray(vocab, np.float64)
    for start in range(0, n, batch_size):
        idx = list(range(start, min(n, start + batch_size)))
        scenes = [ds[i] for i in idx]
        plans: list[np.ndarray] = []
        if model is not None:
            inp = batch_inputs([s.obs for s in scenes], image_hw, camera_crop).to(device)
            t0 = time.perf_counter()
            out = model.plan(inp, k=num_candidates)  # once; each rule reselects from the same scores
            plan_time += time.perf_counter() - t0
            plan_count += len(idx)
            plans = [(out if w is None else out.reselect(w)).trajectory.float().cpu().numpy() for w in rules.values()]
        for b, scene in enumerate(scenes):
            key = (shard_key, scene.scene_id, mode)
            ctx = cache.get(key) if cache is not None else None
            if ctx is None:
                ctx = build_context(scene.world, ego=scene.ego_spec, mode=mode)
                if cache is not None:
                    cache[key] = ctx
            trajs = [p[b].astype(np.float64) for p in plans]
            if baselines:
                trajs.append(constant_velocity_trajectory(scene.obs))
                trajs.append(np.asarray(scene.expert_future, np.float64))
                if label_table is not None and scene.scene_id in label_table:
                    vl = label_table.vocab_labels(scene.scene_id)
                    best = int(np.argmax(vl[:, label_table.columns.index(LabelCol.PDMS.name)]))
                else:
                    vl = score(ctx, vocab64).matrix(np.float64)
                    best = int(np.argmax(vl[:, LabelCol.PDMS]))
                trajs.append(vocab64[best])
            lab = score(ctx, np.stack(trajs)).matrix(np.float64)
            row: dict[str, Any] = {"scene_id": scene.scene_id}
            for m, vals in zip(methods, lab):
                picked = np.array([vals[LabelCol[c]] for c in REPORT_COLUMNS])
                sums[m] += picked
                for c, v in zip(REPORT_COLUMNS, picked):
                    row[f"{m}.{c}"] = round(float(v), 6)
            rows.append(row)
    ds.close()
    table = {m: {c: float(100.0 * v / n) for c, v in zip(REPORT_COLUMNS, sums[m])} for m in methods}
    return EvalResult(table=table, rows=rows, num_scenes=n,
                      plan_latency_ms=1000.0 * plan_time / max(plan_count, 1))
