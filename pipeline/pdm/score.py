"""Score K candidate trajectories of one scene with NAVSIM PDM Score semantics (v1.1 PDMS or v2 EPDMS without EC).

Public entry points: :func:`score` (vectorised over candidates) and :func:`score_scene_file` (plain-array scene file
in, one array per label out; backs ``dawam-pipeline score-scene``).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from dawam_core.se2 import to_local_xy
from pipeline.pdm.context import SIM_TIMES_S, Mode, ReferenceInfo, SceneContext, prepare_context
from pipeline.pdm.evaluate import aggregate, evaluate_states
from pipeline.pdm.labels import LabelCol, Labels
from pipeline.pdm.reference import plan_reference
from pipeline.pdm.simulate import resample_poses, simulate
from pipeline.types import FUTURE_DT_S, PACIFICA, EgoSpec, PlainScene


def build_context(scene: PlainScene, *, ego: EgoSpec = PACIFICA, mode: Mode = "v1",
                  reference_poses: np.ndarray | None = None, reference_times_s: np.ndarray | None = None,
                  ego_history: np.ndarray | None = None, source: str = "<scene>") -> SceneContext:
    """Build the per-scene context, EP reference included.

    Args:
        scene: plain-array scene (any metric frame; shards use the t0 rear-axle frame).
        ego: ego dimensions (default: Pacifica, NAVSIM's ego).
        mode: "v1" (NAVSIM v1.1 PDMS) or "v2" (EPDMS without EC).
        reference_poses: optional (R, 3) rear-axle poses of the EP reference in the *scene* frame at
            ``reference_times_s`` (R,) seconds after t0 (the golden ``ref_poses``/``ref_times``); the t0 ego pose is
            prepended. None: the built-in PDM-Closed-style planner (:mod:`pipeline.pdm.reference`).
        ego_history: optional (H, 11) v2 history states in the local frame for HC.
        source: name used in error messages.
    """
    ctx = prepare_context(scene, ego=ego, mode=mode, ego_history=ego_history, source=source)
    origin = ctx.world_from_local
    init = ctx.init_state
    if reference_poses is not None:
        if reference_times_s is None or len(reference_times_s) != len(reference_poses):
            raise ValueError(f"{source}: reference_times_s must be given with reference_poses, same length")
        rp = np.asarray(reference_poses, np.float64)
        local = np.concatenate([to_local_xy(rp[:, :2], origin), (rp[:, 2] - origin[2])[:, None]], axis=1)
        poses = np.concatenate([np.zeros((1, 3)), local], axis=0)[None]
        times = np.concatenate([[0.0], np.asarray(reference_times_s, np.float64)])
        ref_xyh = resample_poses(poses, times, SIM_TIMES_S)
        ref_states = simulate(ref_xyh, init, ego)
        src = "given"
        ev = evaluate_states(ctx, ref_states)
    else:
        ref_states, ev = plan_reference(ctx)
        src = "pdm_closed_style"
    masked = float(ev["progress_raw_m"][0] * ev["multiplier"][0])
    info = ReferenceInfo(states=ref_states, source=src, raw_progress_m=float(ev["progress_raw_m"][0]),
                         masked_progress_m=masked, labels={k: float(v[0]) for k, v in ev.items()
                                                           if isinstance(v, np.ndarray) and v.shape == (1,)})
    return dataclasses.replace(ctx, reference=info)


def candidate_times_s(num_poses: int, dt_s: float) -> np.ndarray:
    return dt_s * np.arange(1, num_poses + 1)


def score(ctx: SceneContext, candidates: np.ndarray, *, dt_s: float = FUTURE_DT_S) -> Labels:
    """Label K candidates (K, T, 3) of rear-axle poses ``x, y, heading`` in the t0 rear-axle frame at ``dt_s``
    spacing (t = dt_s .. T*dt_s; default 8 poses at 0.5 s; e.g. 40 poses at 0.1 s also work).

    Each candidate is resampled to 41 states at 0.1 s (holding its last pose past its end), simulated from the logged
    t0 state with the LQR tracker + bicycle model, scored, and its EP normalised pairwise against the scene reference.
    """
    cand = np.asarray(candidates, np.float64)
    if cand.ndim == 2 and cand.shape[1] == 3:
        cand = cand[None]  # a single trajectory
    if cand.ndim != 3 or cand.shape[2] != 3 or cand.shape[1] < 1:
        raise ValueError(f"candidates must be (K, T, 3) poses, got shape {cand.shape}")
    if not np.all(np.isfinite(cand)):
        raise ValueError("candidates contain non-finite values")
    if ctx.reference is None:
        raise ValueError("SceneContext has no reference; build it with build_context()")
    timings: dict = {}
    t0 = time.perf_counter()
    kk, tt, _ = cand.shape
    if kk == 0:
        e = np.zeros(0)
        return Labels(mode=ctx.mode, nc=e, dac=e, ddc=e, ep=e, ttc=e, c=e, pdms=e, progress_raw_m=e,
                      collision_step=e, ttc_step=e, collision_agent=np.zeros(0, np.int64), dac_step=e, tlc=e, lk=e,
                      hc=e, epdms=e)
    poses = np.concatenate([np.zeros((kk, 1, 3)), cand], axis=1)
    times = np.concatenate([[0.0], candidate_times_s(tt, dt_s)])
    ref_xyh = resample_poses(poses, times, SIM_TIMES_S)
    states = simulate(ref_xyh, ctx.init_state, ctx.ego)
    timings["simulation"] = time.perf_counter() - t0
    ev = evaluate_states(ctx, states, timings)
    agg = aggregate(ctx, ev, ctx.reference.masked_progress_m)
    timings["total"] = time.perf_counter() - t0
    return Labels(mode=ctx.mode, nc=ev["nc"], dac=ev["dac"], ddc=ev["ddc"], ep=agg["ep"], ttc=ev["ttc"], c=ev["c"],
                  pdms=agg["pdms"], progress_raw_m=ev["progress_raw_m"], collision_step=ev["collision_step"],
                  ttc_step=ev["ttc_step"], collision_agent=ev["collision_agent"], dac_step=ev["dac_step"],
                  tlc=ev["tlc"], lk=ev["lk"], hc=ev["hc"], epdms=agg["epdms"], timings_s=timings)


SCORE_FILE_KEYS = ("nc", "dac", "ddc", "ep", "ttc", "c", "pdms", "progress_raw_m", "collision_step", "ttc_step")


def score_scene_file(scene_npz: Path, candidates: np.ndarray | None = None, mode: str = "v1",
                     out_npz: Path | None = None) -> Labels:
    """Score a plain-array scene file (the golden ``straight_scene.npz`` format, docs/labels.md).

    ``candidates`` None: the file's ``candidates`` key. The reference is the file's ``ref_poses``/``ref_times`` when
    present, else the built-in PDM-Closed-style planner. Writes one array per label (``SCORE_FILE_KEYS``, plus
    ``collision_agent``/``dac_step`` and, in v2, ``tlc``/``lk``/``hc``/``epdms``) to ``out_npz`` when given.
    """
    scene_npz = Path(scene_npz)
    try:
        loaded = np.load(scene_npz, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        if isinstance(e, FileNotFoundError):
            raise
        raise ValueError(f"{scene_npz}: not a readable scene .npz ({e})") from None
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        raise ValueError(f"{scene_npz}: is a single .npy array, expected a scene .npz with the keys "
                         f"{list(PlainScene.KEYS)} (docs/formats.md); pass trajectories with --candidates")
    with loaded as z:
        arrays = {k: z[k] for k in z.files}
    scene = PlainScene.from_arrays(arrays, source=str(scene_npz))
    if candidates is None:
        if "candidates" not in arrays:
            raise ValueError(f"{scene_npz}: no 'candidates' key and no candidates given")
        candidates = arrays["candidates"]
    ref_p = arrays.get("ref_poses")
    ref_t = arrays.get("ref_times")
    ctx = build_context(scene, mode=mode, reference_poses=ref_p, reference_times_s=ref_t, source=str(scene_npz))
    labels = score(ctx, candidates)
    if out_npz is not None:
        _write_npz(Path(out_npz), labels)
    return labels


def _write_npz(path: Path, labels: Labels) -> None:
    from dawam_core.io import atomic_save_npz

    data = {k: getattr(labels, k) for k in SCORE_FILE_KEYS}
    data["collision_agent"] = labels.collision_agent
    data["dac_step"] = labels.dac_step
    if labels.mode == "v2":
        for k in ("tlc", "lk", "hc", "epdms"):
            data[k] = getattr(labels, k)
    data["mode"] = np.array(labels.mode)
    atomic_save_npz(path, data)


def label_scenes(scenes: Any, trajectories: np.ndarray, mode: str = "v1") -> tuple[np.ndarray, np.ndarray]:
    """Label ``trajectories`` (K×8×3) and each scene's expert in every scene → (S, K, F), (S, F) float32."""
    vocab_rows, expert_rows = [], []
    for scene in scenes:
        ctx = build_context(scene.world, ego=scene.ego_spec, mode=mode)
        cands = np.concatenate([trajectories, scene.expert_future[None].astype(np.float64)], 0)
        m = score(ctx, cands).matrix(np.float32)
        vocab_rows.append(m[:-1])
        expert_rows.append(m[-1])
    k = trajectories.shape[0]
    if not vocab_rows:
        return np.zeros((0, k, len(LabelCol)), np.float32), np.zeros((0, len(LabelCol)), np.float32)
    return np.stack(vocab_rows), np.stack(expert_rows)
