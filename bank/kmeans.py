"""k-means vocabularies of trajectories (k-means++ init, Lloyd iterations in torch on CPU or CUDA) and coverage.

Determinism: the initial centres are drawn with a ``torch.Generator`` seeded from ``seed``; ties in the assignment go
to the lowest centre index; empty clusters are re-seeded with the points farthest from their centres (ties to the lowest
point index). On CPU with a fixed thread count the result is bit-identical across runs; on CUDA the centre sums use
atomic adds, so the last bits can differ between runs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from bank.retrieval import DISTANCES, Retriever
from bank.schema import POSES_2HZ, TrajCol
from dawam_core.se2 import wrap_angle

# Rows of the (N, k) distance matrix per chunk in the assignment step: about 128 MiB of float32.
_ASSIGN_BUDGET = 1 << 25


@dataclass(frozen=True)
class KMeansResult:
    """Result of :func:`kmeans`.

    Attributes:
        centers: (k, D) float32 numpy array.
        assign: (N,) int64 cluster of every point (with respect to ``centers``).
        inertia_history: sum of squared distances to the assigned centre after each assignment step
            (non-increasing up to float32 rounding); ``[0.0]`` when k == N.
        iterations: Lloyd iterations run.
    """

    centers: np.ndarray
    assign: np.ndarray
    inertia_history: list[float]
    iterations: int


def _assign(x: torch.Tensor, centers: torch.Tensor, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest centre of each point (ties: lowest index) and the squared distance to it, chunked over points."""
    c_sq = (centers * centers).sum(dim=1)
    assign = torch.empty(x.shape[0], dtype=torch.int64, device=x.device)
    d_sq = torch.empty(x.shape[0], dtype=x.dtype, device=x.device)
    for s in range(0, x.shape[0], batch_size):
        xb = x[s:s + batch_size]
        # ||c||^2 - 2 x.c ranks the centres (||x||^2 is constant per row); min(dim) returns the first minimum and is
        # several times faster than argmin on CPU.
        scores = torch.addmm(c_sq[None], xb, centers.T, alpha=-2.0)
        a = scores.min(dim=1).indices
        assign[s:s + batch_size] = a
        d_sq[s:s + batch_size] = ((xb - centers[a]) ** 2).sum(dim=1)  # exact, not the cancellation-prone expansion
    return assign, d_sq


def _kmeanspp(x: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    """k-means++ seeding: indices (k,) of the initial centres."""
    n = x.shape[0]
    idx = torch.empty(k, dtype=torch.int64, device=x.device)
    first = torch.randint(n, (1,), generator=gen, device=x.device)
    idx[0] = first[0]
    d_sq = ((x - x[first]) ** 2).sum(dim=1)
    for j in range(1, k):
        cum = torch.cumsum(d_sq.double(), dim=0)
        total = cum[-1]
        if total > 0:
            # Sample proportionally to d^2 by inverting the cumulative sum (multinomial is ~50x slower per call).
            u = torch.rand(1, generator=gen, device=x.device, dtype=torch.float64) * total
            nxt = torch.searchsorted(cum, u, right=True).clamp_(max=n - 1)
        else:  # every point coincides with a centre (duplicates): take the lowest index not chosen yet
            taken = torch.zeros(n, dtype=torch.bool, device=x.device)
            taken[idx[:j]] = True
            nxt = torch.nonzero(~taken)[0]
        idx[j] = nxt[0]
        d_sq = torch.minimum(d_sq, ((x - x[nxt]) ** 2).sum(dim=1))
    return idx


def kmeans(x: np.ndarray | torch.Tensor, k: int, *, seed: int, iters: int = 100, tol: float = 1e-6,
           device: str | torch.device = "cpu", batch_size: int | None = None, init: str = "k-means++"
           ) -> KMeansResult:
    """Lloyd's k-means with k-means++ initialisation.

    Args:
        x: (N, D) points.
        k: number of clusters, 1 <= k <= N (k == N returns the points themselves).
        seed: seed of the ``torch.Generator`` used for the initialisation.
        iters: maximum Lloyd iterations (assignment + update).
        tol: stop when the relative inertia decrease of an iteration is below this.
        device: "cpu" or a CUDA device.
        batch_size: points per chunk of the (chunk, k) distance matrix (default: about 128 MiB).
        init: "k-means++" or "random" (k distinct points uniformly; for comparisons).

    Returns:
        :class:`KMeansResult`.
    """
    xt = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
    if xt.ndim != 2 or xt.shape[0] == 0 or xt.shape[1] == 0:
        raise ValueError(f"kmeans: expected points of shape (N, D), got {tuple(xt.shape)}")
    n = int(xt.shape[0])
    if not 1 <= k <= n:
        raise ValueError(f"kmeans: k={k} must be in [1, N={n}]")
    if init not in ("k-means++", "random"):
        raise ValueError(f"kmeans: unknown init {init!r}")
    dev = torch.device(device)
    xt = xt.to(device=dev, dtype=torch.float32)
    if not torch.isfinite(xt).all():
        raise ValueError("kmeans: non-finite points")
    if k == n:
        return KMeansResult(xt.cpu().numpy().copy(), np.arange(n, dtype=np.int64), [0.0], 0)

    # Centre the data: smaller magnitudes make the ||c||^2 - 2 x.c ranking less prone to float32 cancellation.
    mean = xt.mean(dim=0)
    xc = xt - mean
    bs = batch_size or max(1, _ASSIGN_BUDGET // k)
    gen = torch.Generator(device=dev)
    gen.manual_seed(int(seed))
    if init == "k-means++":
        start = _kmeanspp(xc, k, gen)
    else:
        start = torch.randperm(n, generator=gen, device=dev)[:k]
    centers = xc[start].clone()

    history: list[float] = []
    assign, d_sq = _assign(xc, centers, bs)
    history.append(float(d_sq.double().sum()))
    it = 0
    for it in range(1, iters + 1):
        counts = torch.bincount(assign, minlength=k)
        sums = torch.zeros_like(centers).index_add_(0, assign, xc)
        nonempty = counts > 0
        centers = torch.where(nonempty[:, None], sums / counts.clamp(min=1)[:, None].to(sums.dtype), centers)
        empty = torch.nonzero(~nonempty).flatten()
        if empty.numel():
            # Re-seed empty clusters at the points farthest from their centres (stable: ties to the lowest index).
            far = torch.argsort(d_sq, descending=True, stable=True)[:empty.numel()]
            centers[empty] = xc[far]
        assign, d_sq = _assign(xc, centers, bs)
        history.append(float(d_sq.double().sum()))
        prev, cur = history[-2], history[-1]
        if prev - cur <= tol * max(prev, 1e-12) and (empty.numel() == 0 or cur == 0.0):
            break
    return KMeansResult((centers + mean).cpu().numpy().astype(np.float32), assign.cpu().numpy(), history, it)


def trajectory_features(poses: np.ndarray, yaw_weight_m: float = 1.0) -> np.ndarray:
    """(N, T, 3) poses -> (N, 3T) float32 features ``[x_0, y_0, w*yaw_0, x_1, ...]`` with yaw unwrapped along time.

    ``yaw_weight_m`` (metres per radian) sets how much heading counts next to position; 1.0 is the plain flattening
    public planners use. Yaw is unwrapped from the t0 heading (0) so that a U-turn does not average +pi and -pi to 0.
    """
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"poses: expected shape (N, T, 3), got {p.shape}")
    f = p.copy()
    yaw0 = np.concatenate([np.zeros((p.shape[0], 1)), p[..., TrajCol.YAW]], axis=1)
    f[..., TrajCol.YAW] = np.unwrap(yaw0, axis=1)[:, 1:] * yaw_weight_m
    return f.reshape(p.shape[0], -1).astype(np.float32)


def build_vocabulary(poses: np.ndarray, k: int, seed: int, *, yaw_weight_m: float = 1.0, iters: int = 100,
                     tol: float = 1e-6, device: str | torch.device = "cpu", batch_size: int | None = None,
                     return_result: bool = False) -> np.ndarray | tuple[np.ndarray, KMeansResult]:
    """A (k, 8, 3) float32 trajectory vocabulary: k-means over flattened poses (see :func:`trajectory_features`).

    The centre of a cluster is the per-pose mean of its members (x, y and unwrapped yaw, wrapped back to [-pi, pi)),
    whatever ``yaw_weight_m``; the weight only changes which trajectories are grouped together.

    Args:
        poses: (N, 8, 3) poses at 0.5 .. 4.0 s in the t0 rear-axle frame.
        k: vocabulary size (<= N).
        seed: k-means++ seed.
        return_result: also return the :class:`KMeansResult` (assignments, inertia history).
    """
    p = np.asarray(poses)
    if p.ndim != 3 or p.shape[1:] != (POSES_2HZ, 3):
        raise ValueError(f"poses: expected shape (N, {POSES_2HZ}, 3), got {p.shape}")
    if yaw_weight_m <= 0:
        raise ValueError("yaw_weight_m must be > 0")
    res = kmeans(trajectory_features(p, yaw_weight_m), k, seed=seed, iters=iters, tol=tol, device=device,
                 batch_size=batch_size)
    vocab = res.centers.reshape(k, POSES_2HZ, 3).astype(np.float64)
    vocab[..., TrajCol.YAW] = wrap_angle(vocab[..., TrajCol.YAW] / yaw_weight_m)
    vocab = vocab.astype(np.float32)
    return (vocab, res) if return_result else vocab


def coverage(poses: np.ndarray, vocab: np.ndarray, distance: str = "ade",
             bins: Sequence[float] | np.ndarray | None = None) -> dict[str, Any]:
    """How well a vocabulary covers trajectories: distance from each trajectory to its nearest vocabulary entry.

    Args:
        poses: (N, T, 3) trajectories (e.g. the bank's experts).
        vocab: (K, T, 3) vocabulary.
        distance: one of ``bank.retrieval.DISTANCES``.
        bins: finite histogram edges in m (default 0, 0.1, ..., 2.0); larger distances are counted in
            ``hist_above``.

    Returns:
        JSON-ready dict: ``distance``, ``n``, ``k``, ``mean``, ``p50``, ``p90``, ``p99``, ``max`` (m),
        ``hist_edges_m``, ``hist_counts`` (len(edges) - 1 counts), ``hist_above``, ``nearest_usage`` (how many
        entries are somebody's nearest).
    """
    if distance not in DISTANCES:
        raise ValueError(f"unknown distance {distance!r}; choose one of {DISTANCES}")
    idx = Retriever(vocab, distance).knn(poses, 1)[1][:, 0]
    # The reported distances are recomputed in float64 from the nearest entries, elementwise with a fixed summation
    # order, so the statistics (stored in build-bank's records) are the same bytes in every run.
    q_xy = np.asarray(poses, dtype=np.float64)[..., :2]
    v_xy = np.asarray(vocab, dtype=np.float64)[idx][..., :2]
    norms = np.sqrt(np.square(q_xy[..., 0] - v_xy[..., 0]) + np.square(q_xy[..., 1] - v_xy[..., 1]))  # (N, T)
    if distance == "fde":
        d = norms[:, -1]
    elif distance == "max":
        d = norms.max(axis=1)
    else:
        d = norms[:, 0].copy()
        for t in range(1, norms.shape[1]):
            d += norms[:, t]
        d /= norms.shape[1]
    edges = np.asarray(bins if bins is not None else np.round(np.arange(0, 2.01, 0.1), 2), dtype=np.float64)
    if edges.ndim != 1 or edges.size < 2 or not np.isfinite(edges).all() or np.any(np.diff(edges) <= 0):
        raise ValueError("bins: expected at least two finite, increasing edges")
    counts, _ = np.histogram(d, bins=edges)
    p50, p90, p99 = np.percentile(d, [50, 90, 99])
    return {
        "distance": distance,
        "n": int(d.size),
        "k": int(np.asarray(vocab).shape[0]),
        "mean": math.fsum(d.tolist()) / d.size,
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(d.max()),
        "hist_edges_m": [float(e) for e in edges],
        "hist_counts": [int(c) for c in counts],
        "hist_above": int((d > edges[-1]).sum()),
        "nearest_usage": int(np.unique(idx).size),
    }
