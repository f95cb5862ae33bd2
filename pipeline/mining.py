"""Expert-proximate, safety-critical hard negatives (paper §3.4): the mining algorithm.

For every scene: retrieve the bank trajectories within ``eps_geo`` of the expert (exact retrieval, ``bank.retrieval``;
when more than ``max_retrieved`` qualify, by default they are taken evenly over the distance ranks, so that a dense
bank does not fill the budget with near-copies of the expert that never fail), optionally add perturbed copies of
the expert when the bank offers fewer than ``min_candidates`` close ones, label all
candidates *in this scene* with the PDM labeler (``build_context`` once, one ``score`` call with the expert last: the
label stage's code path), and keep those whose safety degrades past ``eps_safety`` relative to the expert.

Safety rule (``safety``):

* ``factor``: the expert passes a safety factor (value 1; NC, DAC, TTC by default, DDC optionally) and the candidate
  fails it (value < 1; an NC of 0.5, a static-object collision, counts as a failure).
* ``pdms_drop``: ``PDMS(expert) - PDMS(candidate) > pdms_drop``.
* ``factor_or_pdms`` (default): either.

NAVSIM's human filter is mirrored: a factor the expert itself fails never qualifies a negative (an expert that leaves
the drivable area makes DAC useless as a signal in that scene).

Exclusions (``exclude_same_scene``): raw expert entries (``SourceKind.EXPERT``) of the *same log* whose t0 lies within
``same_log_window_s`` of the scene's t0 are not candidates: they are the same drive seen a few tenths of a second
apart, near-duplicates of the expert that would crowd out the counterfactuals. Augmented bank copies (mirrored,
shifted, re-timed, rotated) of those experts stay: they are counterfactual by construction.

Selection: qualifying candidates are deduplicated (1 cm grid), then taken round-robin over failure kinds, each kind's
queue sorted by distance to the expert (so the first pick is the closest negative overall), up to ``max_per_scene``;
the kept negatives are stored sorted by distance. The primary failure kind of a candidate is its most severe qualifying
failure (collision, offroad, ttc, ddc, pdms_drop, in that order); ``first_failure_s`` is when that failure starts.

The stage is :mod:`pipeline.stages.mine`; the file format :mod:`pipeline.formats.negatives`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np

from dawam_core.config import field_help, to_dict
from dawam_core.io import sha256_file
from pipeline.types import FUTURE_POSES, LOG_DT_S, Scene


class FailureKind(IntEnum):
    """Why a negative qualified; the order is the tie-break precedence (bit ``1 << kind`` in ``failure_mask``)."""

    COLLISION = 0  # expert NC = 1, candidate NC < 1
    OFFROAD = 1  # expert DAC = 1, candidate DAC = 0
    TTC = 2  # expert TTC = 1, candidate TTC = 0
    DDC = 3  # expert DDC = 1, candidate DDC < 1 (only when "DDC" is in factors)
    PDMS_DROP = 4  # PDMS(expert) - PDMS(candidate) > pdms_drop


FAILURE_NAMES: Final[tuple[str, ...]] = ("collision", "offroad", "ttc", "ddc", "pdms_drop")
FACTOR_KIND: Final[dict[str, FailureKind]] = {"NC": FailureKind.COLLISION, "DAC": FailureKind.OFFROAD,
                                              "TTC": FailureKind.TTC, "DDC": FailureKind.DDC}
# Labels field holding the first failing 0.1 s step of each factor kind (inf = none); the labeler reports no DDC
# step, so DDC negatives carry none.
_STEP_FIELD: Final[dict[FailureKind, str]] = {FailureKind.COLLISION: "collision_step", FailureKind.OFFROAD: "dac_step",
                                              FailureKind.TTC: "ttc_step"}


class PerturbCol(IntEnum):
    """Columns of ``perturb_params``: lateral shift (m, + = left), speed scale, heading offset (rad, + = left)."""

    LATERAL_M = 0
    SPEED_SCALE = 1
    HEADING_RAD = 2


IDENTITY_PERTURBATION: Final[tuple[float, float, float]] = (0.0, 1.0, 0.0)

@dataclass(frozen=True, kw_only=True)
class MineConfig:
    """Config of the mining stage (``[mine]`` table)."""

    eps_geo: float = field_help("geometric radius: candidates with distance to the expert < eps_geo (m)", default=1.0)
    distance: Literal["ade", "fde", "max"] = field_help(
        "trajectory distance: ade (mean xy displacement), fde (final), max (maximum)", default="ade")
    safety: Literal["factor_or_pdms", "factor", "pdms_drop"] = field_help(
        "eps_safety rule: the expert passes a factor the candidate fails, and/or the PDMS drop exceeds pdms_drop",
        default="factor_or_pdms")
    pdms_drop: float = field_help("PDMS(expert) - PDMS(candidate) above this qualifies (rule pdms_drop)", default=0.3)
    factors: tuple[str, ...] = field_help("safety factors of the factor rule (NC, DAC, TTC, DDC)",
                                          default=("NC", "DAC", "TTC"))
    max_per_scene: int = field_help("negatives kept per scene (closest first, spread over failure kinds)", default=16)
    max_retrieved: int = field_help("bank entries labelled per scene (see retrieval_order)", default=512)
    retrieval_order: Literal["spread", "closest"] = field_help(
        "when more than max_retrieved entries lie within eps_geo: spread = evenly over the distance ranks (the "
        "closest always kept; covers the decision boundary), closest = the nearest ones", default="spread")
    retrieval_pool: int = field_help("spread: at most this many nearest entries are ranked (bounds the cost)",
                                     default=8192)
    exclude_same_scene: bool = field_help(
        "skip raw expert entries of the same log within same_log_window_s of t0 (near-duplicates of the expert)",
        default=True)
    same_log_window_s: float = field_help("time window of exclude_same_scene (s)", default=2.0)
    perturb: bool = field_help("add perturbed expert copies when the bank offers < min_candidates close ones",
                               default=True)
    min_candidates: int = field_help("bank candidates below which perturbations are added", default=64)
    lateral_offsets_m: tuple[float, ...] = field_help(
        "perturbation: final lateral shifts of the expert (m, + = left; smooth ramp from t0)",
        default=(-1.6, -1.2, -0.8, -0.4, 0.4, 0.8, 1.2, 1.6))
    speed_scales: tuple[float, ...] = field_help("perturbation: progress scales of the expert along its path",
                                                 default=(0.7, 0.8, 0.9, 0.95, 1.05, 1.1, 1.2, 1.3))
    heading_offsets_rad: tuple[float, ...] = field_help(
        "perturbation: rigid yaw offsets of the expert about t0 (rad, + = left)", default=(-0.06, -0.03, 0.03, 0.06))
    mode: Literal["v1", "v2"] = field_help("label mode: v1 = NAVSIM v1.1 PDMS, v2 = EPDMS without EC", default="v1")
    split: str = field_help("mine only this split (empty = all)", default="")
    workers: int = field_help("parallel workers (0 = inline)", default=0)
    backend: Literal["", "serial", "process", "ray"] = field_help(
        "executor: process pool or Ray tasks (same per-shard function)", default="")
    force: bool = field_help("re-mine shards that are already done", default=False)

    def __post_init__(self) -> None:
        if not self.eps_geo > 0:
            raise ValueError("eps_geo must be > 0")
        if not 0 <= self.pdms_drop <= 1:
            raise ValueError("pdms_drop must be in [0, 1]")
        bad = [f for f in self.factors if f not in FACTOR_KIND]
        if bad:
            raise ValueError(f"factors: unknown {bad}; choose from {list(FACTOR_KIND)}")
        if self.safety != "pdms_drop" and not self.factors:
            raise ValueError(f"safety={self.safety!r} needs at least one factor")
        if self.max_per_scene < 1 or self.max_retrieved < 1 or self.retrieval_pool < 1:
            raise ValueError("max_per_scene and max_retrieved must be >= 1")
        if self.min_candidates < 0 or self.same_log_window_s < 0 or self.workers < 0:
            raise ValueError("min_candidates, same_log_window_s and workers must be >= 0")
        if any(s < 0 for s in self.speed_scales):
            raise ValueError("speed_scales must be >= 0")

    def mining_dict(self) -> dict[str, Any]:
        """The fields that change the output (not workers/backend/force/split)."""
        return {k: v for k, v in to_dict(self).items() if k not in ("workers", "backend", "force", "split")}


# ---------------------------------------------------------------------------------------------- pure functions


def perturbation_grid(cfg: MineConfig) -> np.ndarray:
    """(P, 3) perturbation parameters (:class:`PerturbCol`): each lateral offset, speed scale and heading offset
    alone, the others at identity."""
    rows = [(float(v), 1.0, 0.0) for v in cfg.lateral_offsets_m]
    rows += [(0.0, float(v), 0.0) for v in cfg.speed_scales]
    rows += [(0.0, 1.0, float(v)) for v in cfg.heading_offsets_rad]
    rows = [r for r in rows if r != IDENTITY_PERTURBATION]
    return np.array(rows, np.float64).reshape(-1, 3)


def perturb_expert(expert_10hz: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Perturbed copies of one expert: (40, 3) 10 Hz poses, (P, 3) :class:`PerturbCol` → (P, 8, 3) 2 Hz poses.

    Order of application: speed scale (re-timing along the path), lateral shift, heading rotation about t0.
    """
    from bank.augment import perturb_heading, perturb_lateral, perturb_longitudinal, resample_10hz_to_2hz

    p = np.broadcast_to(np.asarray(expert_10hz, np.float64), (len(params),) + expert_10hz.shape)
    p = perturb_longitudinal(p, params[:, PerturbCol.SPEED_SCALE])
    p = perturb_lateral(p, params[:, PerturbCol.LATERAL_M])
    p = perturb_heading(p, params[:, PerturbCol.HEADING_RAD])
    return resample_10hz_to_2hz(p)


def qualifying_failures(cand: np.ndarray, expert: np.ndarray, cfg: MineConfig, columns: list[str]) -> np.ndarray:
    """Which failure kinds qualify each candidate as a negative.

    Args:
        cand: (K, F) candidate labels; ``expert``: (F,) the expert's labels in the same scene; ``columns``: names.

    Returns:
        (K, len(FailureKind)) bool. A factor kind qualifies only where the expert passes that factor (human filter).
    """
    col = {c: i for i, c in enumerate(columns)}
    q = np.zeros((cand.shape[0], len(FailureKind)), bool)
    if cfg.safety in ("factor", "factor_or_pdms"):
        for f in cfg.factors:
            j = col[f]
            q[:, FACTOR_KIND[f]] = (expert[j] >= 1.0) & (cand[:, j] < 1.0)
    if cfg.safety in ("pdms_drop", "factor_or_pdms"):
        j = col["PDMS"]
        q[:, FailureKind.PDMS_DROP] = (expert[j] - cand[:, j]) > cfg.pdms_drop
    return q


def failure_steps(labels: Any, k: int) -> np.ndarray:
    """(K, len(FailureKind)) first failing 0.1 s step per kind (inf = none or unknown) from a labeler result."""
    steps = np.full((k, len(FailureKind)), np.inf)
    for kind, name in _STEP_FIELD.items():
        steps[:, kind] = np.asarray(getattr(labels, name), np.float64)[:k]
    return steps


def primary_failure(qual: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Primary kind (the most severe qualifying one, in :class:`FailureKind` order) and its first failing step.

    Severity rather than time decides: a collision is usually preceded by a TTC violation, and the collision is what
    makes the trajectory a negative.

    Args:
        qual: (K, 5) bool; ``steps``: (K, 5) float steps (inf unknown).

    Returns:
        ``kind (K,) int`` (-1 where nothing qualifies) and ``step (K,) float`` (inf where unknown / none).
    """
    any_q = qual.any(axis=1)
    kind = np.argmax(qual, axis=1)  # first True = highest precedence
    step = np.take_along_axis(steps, kind[:, None], 1)[:, 0]
    return np.where(any_q, kind, -1), np.where(any_q, step, np.inf)


def select_negatives(dist_m: np.ndarray, kind: np.ndarray, poses: np.ndarray, max_per_scene: int) -> np.ndarray:
    """Indices of the kept negatives: dedup (1 cm), round-robin over kinds by distance, cap; sorted by distance.

    Args:
        dist_m: (K,) distances; ``kind``: (K,) primary kinds (-1 = not a negative); ``poses``: (K, 8, 3).
    """
    cand = np.flatnonzero(kind >= 0)
    if cand.size == 0:
        return cand
    cand = cand[np.lexsort((cand, dist_m[cand]))]  # by distance, ties by candidate order
    keys = np.round(poses[cand].reshape(len(cand), -1).astype(np.float64) * 100.0)
    _, first = np.unique(keys, axis=0, return_index=True)
    cand = cand[np.sort(first)]  # the closest copy of each duplicate group
    k = kind[cand]
    # rank of each candidate inside its kind's distance-sorted queue = its round-robin round
    order = np.argsort(k, kind="stable")
    ks = k[order]
    start = np.searchsorted(ks, ks, side="left")
    rank = np.empty(len(cand), np.int64)
    rank[order] = np.arange(len(cand)) - start
    picked = cand[np.lexsort((np.arange(len(cand)), rank))][:max_per_scene]
    return picked[np.lexsort((picked, dist_m[picked]))]


def scene_t0_ns(scene_ids: np.ndarray) -> np.ndarray:
    """t0 (ns) parsed from ``<log>__<t0_ns>`` scene ids; -1 where the id has another form."""
    out = np.full(len(scene_ids), -1, np.int64)
    for i, s in enumerate(np.asarray(scene_ids).astype(str).tolist()):
        tail = s.rpartition("__")[2]
        if tail.isdigit():
            out[i] = int(tail)
    return out


# ---------------------------------------------------------------------------------------------- bank handle


@dataclass
class BankHandle:
    poses: np.ndarray  # (N, 8, 3) float32 memmap
    log_id: np.ndarray  # (N,) str
    scene_id: np.ndarray  # (N,) str
    t0_ns: np.ndarray  # (N,) int64 (-1 unknown)
    kind: np.ndarray  # (N,) int8 SourceKind
    retriever: Any
    sha: str


_BANKS: dict[tuple[str, str, str], BankHandle] = {}  # per process (and its forked workers): built once per bank


def bank_sha(bank_dir: Path) -> str:
    """Content id of a bank: sha256 of its ``bank.json`` (which holds the sha256 of every bank file)."""
    from bank.schema import INFO_FILE

    p = bank_dir / INFO_FILE
    if not p.exists():
        raise FileNotFoundError(f"{bank_dir}: no {INFO_FILE} (is this a bank directory from build-bank?)")
    return sha256_file(p)


def bank_handle(bank_dir: Path, distance: str) -> BankHandle:
    from bank.io import load_bank
    from bank.retrieval import Retriever

    sha = bank_sha(bank_dir)
    key = (str(bank_dir.resolve()), sha, distance)  # in-memory arrays only: a forked pool worker reuses it
    h = _BANKS.get(key)
    if h is None:
        b = load_bank(bank_dir)
        h = BankHandle(poses=b.poses, log_id=np.asarray(b.meta["log_id"]).astype(str),
                        scene_id=np.asarray(b.meta["scene_id"]).astype(str),
                        t0_ns=(np.asarray(b.meta["t0_ns"], np.int64) if "t0_ns" in b.meta
                               else scene_t0_ns(b.meta["scene_id"])),  # banks built before t0_ns was stored
                        kind=np.asarray(b.meta["kind"], np.int8),
                        retriever=Retriever(b.poses, distance=distance), sha=sha)
        _BANKS.clear()  # one bank per process at a time
        _BANKS[key] = h
    return h


# ---------------------------------------------------------------------------------------------- one scene


@dataclass(frozen=True)
class SceneNegatives:
    """Mining result of one scene (H negatives, F label columns)."""

    poses: np.ndarray  # (H, 8, 3) float32
    labels: np.ndarray  # (H, F) float32
    dist_m: np.ndarray  # (H,) float32
    kind: np.ndarray  # (H,) int8 FailureKind
    failure_mask: np.ndarray  # (H,) int8
    first_failure_s: np.ndarray  # (H,) float32
    agent_index: np.ndarray  # (H,) int32
    agent_id: np.ndarray  # (H,) str
    bank_index: np.ndarray  # (H,) int64 (-1 perturbation)
    bank_kind: np.ndarray  # (H,) int8 (-1 perturbation)
    perturb_params: np.ndarray  # (H, 3) float32
    expert_labels: np.ndarray  # (F,) float32
    num_bank: int
    num_perturb: int


def mine_scene(scene: Scene, bank_poses: np.ndarray, bank_idx: np.ndarray, bank_dist: np.ndarray,
               bank_kind: np.ndarray, cfg: MineConfig, columns: list[str]) -> SceneNegatives:
    """Label the retrieved bank entries (+ perturbations) in ``scene`` and select its hard negatives.

    Args:
        bank_poses: (B, 8, 3) the retrieved entries (already within eps_geo, excluded ones removed), ascending by
            distance; ``bank_idx`` (B,) their bank rows, ``bank_dist`` (B,) distances, ``bank_kind`` (B,) SourceKind.
    """
    from bank.retrieval import pairwise_distance
    from pipeline.pdm import build_context, score

    expert = np.asarray(scene.expert_future, np.float64)[None]  # (1, 8, 3)
    pert_params = np.zeros((0, 3))
    pert_poses = np.zeros((0, FUTURE_POSES, 3))
    if cfg.perturb and len(bank_idx) < cfg.min_candidates:
        grid = perturbation_grid(cfg)
        if len(grid):
            p = perturb_expert(np.asarray(scene.expert_future_10hz, np.float64), grid)
            d = pairwise_distance(expert, p, cfg.distance)[0]
            keep = d < cfg.eps_geo  # the same geometric constraint as bank entries
            pert_params, pert_poses = grid[keep], p[keep]
    cands = np.concatenate([np.asarray(bank_poses, np.float64), pert_poses, expert], 0)
    nb, npt = len(bank_idx), len(pert_params)
    k = nb + npt
    ctx = build_context(scene.world, ego=scene.ego_spec, mode=cfg.mode)
    labels = score(ctx, cands)
    m = np.asarray(labels.matrix(np.float32), np.float32)
    cand_m, expert_m = m[:k], m[k]
    dist = np.concatenate([np.asarray(bank_dist, np.float64),
                           pairwise_distance(expert, pert_poses, cfg.distance)[0] if npt else np.zeros(0)])
    qual = qualifying_failures(cand_m, expert_m, cfg, columns)
    steps = failure_steps(labels, k)
    kind, step = primary_failure(qual, steps)
    sel = select_negatives(dist, kind, cands[:k], cfg.max_per_scene)
    # agent involved in the primary failure, as the labeler reports it (collisions and TTC violations)
    agent = np.where(kind == FailureKind.COLLISION, np.asarray(labels.collision_agent, np.int64)[:k],
                     np.where(kind == FailureKind.TTC, np.asarray(labels.ttc_agent, np.int64)[:k], -1))
    ag = agent[sel]
    tokens = np.asarray(scene.world.agent_tokens).astype(str)
    agent_id = np.array([tokens[a] if 0 <= a < len(tokens) else "" for a in ag.tolist()], dtype=str)
    is_bank = sel < nb
    params = np.tile(np.array(IDENTITY_PERTURBATION), (len(sel), 1))
    params[~is_bank] = pert_params[sel[~is_bank] - nb]
    bidx = np.full(len(sel), -1, np.int64)
    bidx[is_bank] = np.asarray(bank_idx, np.int64)[sel[is_bank]]
    bkind = np.full(len(sel), -1, np.int8)
    bkind[is_bank] = np.asarray(bank_kind, np.int8)[sel[is_bank]]
    bits = (qual[sel].astype(np.int64) << np.arange(len(FailureKind))).sum(axis=1)
    return SceneNegatives(
        poses=cands[sel].astype(np.float32), labels=cand_m[sel], dist_m=dist[sel].astype(np.float32),
        kind=kind[sel].astype(np.int8), failure_mask=bits.astype(np.int8),
        first_failure_s=np.where(np.isfinite(step[sel]), step[sel] * LOG_DT_S, np.nan).astype(np.float32),
        agent_index=ag.astype(np.int32), agent_id=agent_id if len(agent_id) else np.zeros(0, "<U1"),
        bank_index=bidx, bank_kind=bkind,
        perturb_params=params.astype(np.float32), expert_labels=expert_m, num_bank=nb, num_perturb=npt)


def retrieve_for_scenes(scenes: list[Scene], bank: BankHandle, cfg: MineConfig
                        ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per scene ``(dist (B,), bank idx (B,))``: entries with distance < eps_geo, exclusions removed, at most
    ``max_retrieved`` chosen by ``retrieval_order``, ascending by distance; one batched exact query for all scenes."""
    if not scenes:
        return []
    experts = np.stack([np.asarray(s.expert_future, np.float32) for s in scenes])
    slack = int(np.ceil(2 * cfg.same_log_window_s / 0.1)) + 1 if cfg.exclude_same_scene else 0
    pool = cfg.max_retrieved if cfg.retrieval_order == "closest" else max(cfg.retrieval_pool, cfg.max_retrieved)
    hits = bank.retriever.radius(experts, cfg.eps_geo, max_results=pool + slack)
    out = []
    for s, (d, i) in zip(scenes, hits):
        keep = d < cfg.eps_geo  # the paper's strict inequality (retrieval is inclusive)
        if cfg.exclude_same_scene:
            t0 = int(s.obs.t0_ns)
            bt0 = bank.t0_ns[i]
            near = np.where(bt0 >= 0, np.abs(bt0 - t0) <= cfg.same_log_window_s * 1e9,
                            bank.scene_id[i] == s.obs.scene_id)  # unknown t0: only the scene's own entry
            same = (bank.log_id[i] == s.obs.log_id) & (bank.kind[i] == 0) & near
            keep &= ~same
        d, i = d[keep], i[keep]
        if len(d) > cfg.max_retrieved:
            take = spread_ranks(len(d), cfg.max_retrieved) if cfg.retrieval_order == "spread" \
                else np.arange(cfg.max_retrieved)
            d, i = d[take], i[take]
        out.append((d, i))
    return out


def spread_ranks(n: int, m: int) -> np.ndarray:
    """m of the ranks 0..n-1 spaced evenly (0 and n-1 included), ascending; m >= n gives them all."""
    if m >= n:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0.0, n - 1.0, m)).astype(np.int64))
