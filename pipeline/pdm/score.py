"""Score K candidate trajectories of one scene with NAVSIM PDM Score semantics (v1.1 PDMS or v2 EPDMS without EC).

Public entry points: :func:`score` (vectorised over candidates) and :func:`score_scene_file` (plain-array scene file
in, one array per label out; backs ``dawam-pipeline score-scene``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from pathlib import Path
from typing import Any

import numpy as np

from dawam_core.se2 import rotate_vectors, to_local_xy
from pipeline.pdm.context import SIM_TIMES_S, Mode, PendingReference, ReferenceInfo, SceneContext, prepare_context
from pipeline.pdm.evaluate import aggregate, eval_blocks, evaluate_states
from pipeline.pdm.labels import LABELER_VERSION, LabelCol, Labels
from pipeline.pdm.reference import PlannerInputs, plan_reference
from pipeline.pdm.simulate import resample_columns, resample_poses, simulate, simulate_columns
from pipeline.types import FUTURE_DT_S, PACIFICA, EgoSpec, PlainScene, SceneAgentCol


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
            prepended unless the first time is 0 (NAVSIM's cached PDM-Closed trajectory starts at its own t0
            pose). None: PDM-Closed's trajectory (:mod:`pipeline.pdm.reference`).
        ego_history: optional (H, 11) v2 history states in the local frame for HC.
        source: name used in error messages.

    Without ``reference_poses``, a PDM-Closed trajectory stored in the scene for this footprint and mode
    (:func:`with_reference`, done by ``convert``) is used, else it is planned here. The reference is simulated and
    scored together with the first :func:`score` call's candidates (or alone, when ``ctx.reference`` is read
    first): the same values either way.
    """
    ctx = prepare_context(scene, ego=ego, mode=mode, ego_history=ego_history, source=source)
    origin = ctx.world_from_local
    if reference_poses is not None:
        if reference_times_s is None or len(reference_times_s) != len(reference_poses):
            raise ValueError(f"{source}: reference_times_s must be given with reference_poses, same length")
        rp = np.asarray(reference_poses, np.float64)
        local = np.concatenate([to_local_xy(rp[:, :2], origin), (rp[:, 2] - origin[2])[:, None]], axis=1)
        times = np.asarray(reference_times_s, np.float64)
        if abs(times[0]) > 1e-6:  # the t0 ego pose starts a reference that has none (NAVSIM's cached one has its own)
            local = np.concatenate([np.zeros((1, 3)), local], axis=0)
            times = np.concatenate([[0.0], times])
        poses = local[None]
        pending = PendingReference("given", resample_poses(poses, times, SIM_TIMES_S), _solve_reference)
    elif len(scene.reference_poses) and str(scene.reference_key) == reference_key(scene, ego, mode):
        # planned once by convert for exactly this scene, footprint and mode: the same poses, bit for bit
        pending = PendingReference("pdm_closed", np.asarray(scene.reference_poses, np.float64)[None], _solve_reference)
    else:
        poses, _ = plan_reference(ctx, planner_inputs(scene, ctx))
        pending = PendingReference("pdm_closed", poses, _solve_reference)
    return dataclasses.replace(ctx, pending_reference=pending)


def reference_key(scene: PlainScene, ego: EgoSpec, mode: Mode) -> str:
    """What a PDM-Closed trajectory stored in a scene (``PlainScene.reference_poses``) was planned for: the labeler
    version (any change to the planner or the scorer it selects with bumps it), the mode, the ego footprint and a
    digest of the scene's own arrays (so a scene edited after planning never reuses a stale reference)."""
    dims = ",".join(repr(float(v)) for v in (ego.length_m, ego.width_m, ego.rear_axle_to_center_m, ego.wheel_base_m))
    h = hashlib.sha256()
    for k, v in scene.to_arrays().items():
        if k not in ("reference_poses", "reference_key"):
            a = np.ascontiguousarray(v)
            h.update(f"{k}:{a.dtype.str}:{a.shape};".encode())
            h.update(a.data)
    return f"pdm_closed/labeler{LABELER_VERSION}/{mode}/{dims}/{h.hexdigest()[:32]}"


def with_reference(scene: PlainScene, ego: EgoSpec = PACIFICA, mode: Mode = "v1") -> PlainScene:
    """``scene`` with PDM-Closed's trajectory planned and stored (``reference_poses``, ``reference_key``), so that
    later :func:`build_context` calls with the same footprint and mode skip the planning. Plan on the scene as it
    will be read back (e.g. :func:`pipeline.formats.shard.stored_world`): the stored poses are reused as they are."""
    bare = dataclasses.replace(scene, reference_poses=np.zeros((0, 3)), reference_key=np.array(""))
    ctx = prepare_context(bare, ego=ego, mode=mode)
    poses, _ = plan_reference(ctx, planner_inputs(bare, ctx))
    return dataclasses.replace(bare, reference_poses=np.ascontiguousarray(poses[0], np.float64),
                               reference_key=np.array(reference_key(bare, ego, mode)))


def planner_inputs(scene: PlainScene, ctx: SceneContext) -> PlannerInputs:
    """What PDM-Closed sees of a scene at t0, in the context's local frame: the centerline with its headings, the
    agents valid at frame 0, the red on-route connectors at t0, the starting lane's speed limit."""
    origin = ctx.world_from_local
    cl = scene.centerline.astype(np.float64)
    centerline = np.column_stack([to_local_xy(cl[:, :2], origin), cl[:, 2] - origin[2]])
    live = scene.agent_valid[0] & (scene.agent_tokens != "") & (scene.agent_types != "")
    st = scene.agent_states[0, live].astype(np.float64)
    vxy = st[:, [SceneAgentCol.VX, SceneAgentCol.VY]]
    limit = float(scene.speed_limit_mps)
    return PlannerInputs(
        centerline=centerline, speed_limit_mps=limit if np.isfinite(limit) else None,
        object_xy=to_local_xy(st[:, [SceneAgentCol.CX, SceneAgentCol.CY]], origin),
        object_yaw=st[:, SceneAgentCol.YAW] - origin[2], object_length=st[:, SceneAgentCol.LENGTH],
        object_width=st[:, SceneAgentCol.WIDTH],
        object_vxy=rotate_vectors(vxy, -origin[2]),
        object_type=scene.agent_types[live].astype(str),
        red_light_rings=tuple(r for r, on in zip(ctx.red_light_rings, ctx.red_light_on[0]) if on))


def _reference_info(source: str, ref_states: np.ndarray, ev: dict) -> ReferenceInfo:
    masked = float(ev["progress_raw_m"][0] * ev["multiplier"][0])
    labels = {k: float(v[0]) for k, v in ev.items() if isinstance(v, np.ndarray) and v.shape == (1,)}
    return ReferenceInfo(states=np.ascontiguousarray(ref_states), source=source,
                         raw_progress_m=float(ev["progress_raw_m"][0]), masked_progress_m=masked, labels=labels)


def _solve_reference(ctx: SceneContext) -> ReferenceInfo:
    """The reference simulated and scored on its own."""
    p = ctx.pending_reference
    ref_states = simulate(p.poses, ctx.init_state, ctx.ego)
    return _reference_info(p.source, ref_states, evaluate_states(ctx, ref_states))


def _speed_fit_projection(ref_xyh: np.ndarray) -> np.ndarray:
    """The speed-fit projection of :func:`pipeline.pdm.simulate.simulate` for these reference poses (same layout)."""
    d = np.diff(ref_xyh, axis=1)
    h = ref_xyh[:, :-1, 2]
    return np.cos(h) * d[..., 0] + np.sin(h) * d[..., 1]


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
    if ctx.pending_reference is None:
        raise ValueError("SceneContext has no reference; build it with build_context()")
    timings: dict = {}
    t0 = time.perf_counter()
    kk, tt, _ = cand.shape
    if kk == 0:
        e = np.zeros(0)
        return Labels(mode=ctx.mode, nc=e, dac=e, ddc=e, ep=e, ttc=e, c=e, pdms=e, progress_raw_m=e,
                      collision_step=e, ttc_step=e, collision_agent=np.zeros(0, np.int64),
                      ttc_agent=np.zeros(0, np.int64), dac_step=e, tlc=e, lk=e,
                      hc=e, epdms=e)
    times = np.concatenate([[0.0], candidate_times_s(tt, dt_s)])
    # Bounded memory for any K: candidates go through simulation and evaluation in chunks (each >= 64 rows when K
    # is, so that no matrix product changes its rounding); every label is per candidate.
    parts = [_score_chunk(ctx, cand[c0:c1], times, timings) for c0, c1 in eval_blocks(kk, SCORE_CHUNK)]
    ev = parts[0] if len(parts) == 1 else {
        k: (np.concatenate([p[k] for p in parts]) if isinstance(v, np.ndarray) and v.ndim == 1 else v)
        for k, v in parts[0].items()}
    pend = ctx.pending_reference
    agg = aggregate(ctx, ev, pend.info.masked_progress_m)
    timings["total"] = time.perf_counter() - t0
    return Labels(mode=ctx.mode, nc=ev["nc"], dac=ev["dac"], ddc=ev["ddc"], ep=agg["ep"], ttc=ev["ttc"], c=ev["c"],
                  pdms=agg["pdms"], progress_raw_m=ev["progress_raw_m"], collision_step=ev["collision_step"],
                  ttc_step=ev["ttc_step"], collision_agent=ev["collision_agent"], ttc_agent=ev["ttc_agent"],
                  dac_step=ev["dac_step"],
                  tlc=ev["tlc"], lk=ev["lk"], hc=ev["hc"], epdms=agg["epdms"], timings_s=timings)


SCORE_CHUNK = 4096  # candidates simulated and evaluated together (bounds the memory of one score call)


def _score_chunk(ctx: SceneContext, cand: np.ndarray, times: np.ndarray, timings: dict) -> dict:
    """Simulate and evaluate one chunk of candidates (K, T, 3); the first chunk also does a pending reference."""
    t0 = time.perf_counter()
    kk = cand.shape[0]
    poses = np.concatenate([np.zeros((kk, 1, 3)), cand], axis=1)
    ref_cols = resample_columns(poses, times, SIM_TIMES_S)  # (3, S, K)
    pend = ctx.pending_reference
    joint = pend.info is None
    # The reference (if still pending) rides along in the same batch: its rows get their own speed fit (the GEMM
    # as simulate() would do it alone) and their own evaluation block (comfort's GEMMs on exactly its rows);
    # everything else is per row. So both come out exactly as if simulated and scored separately.
    nr = pend.poses.shape[0] if joint else 0
    if joint:
        ref_cols = np.concatenate([np.ascontiguousarray(pend.poses.transpose(2, 1, 0)), ref_cols], axis=2)
        groups = [(0, nr, _speed_fit_projection(pend.poses)), (nr, nr + kk, None)]
    else:
        groups = None
    # Step-major columns all the way: (11, K, S) states, viewed as (K, S, 11) without a copy.
    states = np.moveaxis(simulate_columns(ref_cols, ctx.init_state, ctx.ego, fit_groups=groups), 0, -1)
    timings["simulation"] = timings.get("simulation", 0.0) + time.perf_counter() - t0
    blocks = ([(0, nr)] if nr else []) + [(nr + b0, nr + b1) for b0, b1 in eval_blocks(kk)]
    ev = evaluate_states(ctx, states, timings, blocks=blocks)
    if joint:
        ev_ref = {k: (v[:nr] if isinstance(v, np.ndarray) and v.shape[:1] == (nr + kk,) else v) for k, v in ev.items()}
        ev = {k: (v[nr:] if isinstance(v, np.ndarray) and v.shape[:1] == (nr + kk,) else v) for k, v in ev.items()}
        pend.info = _reference_info(pend.source, states[:1], ev_ref)
    return ev


SCORE_FILE_KEYS = ("nc", "dac", "ddc", "ep", "ttc", "c", "pdms", "progress_raw_m", "collision_step", "ttc_step")


def score_scene_file(scene_npz: Path, candidates: np.ndarray | None = None, mode: str = "v1",
                     out_npz: Path | None = None) -> Labels:
    """Score a plain-array scene file (the golden ``straight_scene.npz`` format, docs/labels.md).

    ``candidates`` None: the file's ``candidates`` key. The reference is the file's ``ref_poses``/``ref_times`` when
    present, else PDM-Closed (:mod:`pipeline.pdm.reference`). Writes one array per label (``SCORE_FILE_KEYS``, plus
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
    data["ttc_agent"] = labels.ttc_agent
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
