"""Exact nearest-neighbour and radius retrieval of trajectories under named displacement distances.

Distances between two trajectories ``a, b`` of T poses (xy only, metres; yaw is ignored):

* ``"ade"``: average displacement, ``mean_t ||a_t - b_t||``;
* ``"fde"``: final displacement, ``||a_T-1 - b_T-1||``;
* ``"max"``: maximum displacement, ``max_t ||a_t - b_t||``.

:class:`Retriever` answers k-nearest and radius queries exactly (same result as brute force, ties broken by the lower
bank index) but prunes with a cheap lower bound evaluated against the whole bank in one vectorised pass:

* ``ade >= ||mean_t a_t - mean_t b_t||`` (triangle inequality on the sum of displacement vectors);
* ``fde`` and ``max >= ||a_T-1 - b_T-1||``.

Per query chunk it takes the ``m`` entries with the smallest bound, computes exact distances for them, and accepts a
query when the ``m``-th smallest bound exceeds its current k-th distance (or radius); the remaining queries retry
with a larger ``m`` (x4) up to the whole bank. All work is batched torch on CPU (float32).
"""

from __future__ import annotations

from typing import Final

import numpy as np
import torch

from bank.schema import TrajCol

DISTANCES: Final[tuple[str, ...]] = ("ade", "fde", "max")

# Float32 slack on the pruning bound (m): the bound and the exact distance are rounded differently, so prune only
# when the bound exceeds the threshold by more than this.
_BOUND_SLACK_M: Final[float] = 1e-3
_LB_BUDGET: Final[int] = 1 << 22  # elements of the (queries x bank) bound matrix per chunk (16 MiB float32)
_EXACT_BUDGET: Final[int] = 1 << 23  # elements of the (pairs x T x 2) displacement tensor per chunk


def _check_distance(distance: str) -> str:
    if distance not in DISTANCES:
        raise ValueError(f"unknown distance {distance!r}; choose one of {DISTANCES}")
    return distance


def _as_xy(poses: np.ndarray | torch.Tensor, name: str, steps: int | None = None) -> torch.Tensor:
    """(N, T, 2 or 3) -> contiguous float32 (N, T, 2) CPU tensor of the xy columns."""
    if isinstance(poses, torch.Tensor):
        arr = poses.detach().cpu().numpy()
    else:
        arr = np.asarray(poses)
    if arr.ndim != 3 or arr.shape[-1] not in (2, 3) or arr.shape[1] < 1:
        raise ValueError(f"{name}: expected shape (N, T, 3), got {arr.shape}")
    if steps is not None and arr.shape[1] != steps:
        raise ValueError(f"{name}: expected {steps} poses per trajectory (like the bank), got shape {arr.shape}")
    xy = np.ascontiguousarray(arr[..., TrajCol.X:TrajCol.Y + 1], dtype=np.float32)
    if not np.isfinite(xy).all():
        raise ValueError(f"{name}: non-finite coordinates")
    return torch.from_numpy(xy)


def _reduce(disp: torch.Tensor, distance: str) -> torch.Tensor:
    """(..., T, 2) displacement vectors -> (...) distance."""
    if distance == "fde":
        return torch.linalg.vector_norm(disp[..., -1, :], dim=-1)
    norms = torch.linalg.vector_norm(disp, dim=-1)
    return norms.mean(dim=-1) if distance == "ade" else norms.amax(dim=-1)


def pairwise_distance(queries: np.ndarray | torch.Tensor, bank: np.ndarray | torch.Tensor,
                      distance: str = "ade") -> np.ndarray:
    """Exact distances between every query and every bank trajectory (brute force, chunked over queries).

    Args:
        queries: (Q, T, 3) poses (only x, y are used).
        bank: (N, T, 3) poses.
        distance: one of :data:`DISTANCES`.

    Returns:
        (Q, N) float32 distances in m.
    """
    _check_distance(distance)
    b = _as_xy(bank, "bank")
    q = _as_xy(queries, "queries", b.shape[1])
    n, t = b.shape[0], b.shape[1]
    out = torch.empty((q.shape[0], n), dtype=torch.float32)
    step = max(1, _EXACT_BUDGET // max(1, n * t * 2))
    for s in range(0, q.shape[0], step):
        out[s:s + step] = _reduce(q[s:s + step, None] - b[None], distance)
    return out.numpy()


def _sort_by_dist_then_index(dist: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sort each row ascending by distance, ties by index (two stable sorts)."""
    order = torch.argsort(idx, dim=-1, stable=True)
    dist, idx = dist.gather(-1, order), idx.gather(-1, order)
    order = torch.argsort(dist, dim=-1, stable=True)
    return dist.gather(-1, order), idx.gather(-1, order)


class Retriever:
    """Exact k-nearest / radius retrieval over a fixed bank of trajectories.

    Args:
        bank_poses: (N, T, 3) poses (e.g. ``TrajectoryBank.poses``; a memmap is copied once into RAM, xy only).
        distance: one of :data:`DISTANCES`.
    """

    def __init__(self, bank_poses: np.ndarray | torch.Tensor, distance: str = "ade") -> None:
        self.distance = _check_distance(distance)
        self._xy = _as_xy(bank_poses, "bank_poses")  # (N, T, 2)
        if self._xy.shape[0] == 0:
            raise ValueError("bank_poses: empty bank")
        self.num_entries, self.num_poses = int(self._xy.shape[0]), int(self._xy.shape[1])
        key = self._key(self._xy)  # (N, 2) point whose distance lower-bounds the trajectory distance
        self._key_x = key[:, 0].contiguous()
        self._key_y = key[:, 1].contiguous()

    def __len__(self) -> int:
        return self.num_entries

    def _key(self, xy: torch.Tensor) -> torch.Tensor:
        return xy.mean(dim=1) if self.distance == "ade" else xy[:, -1]

    def _bound_sq(self, qkey: torch.Tensor) -> torch.Tensor:
        """(Qc, 2) query keys -> (Qc, N) squared lower bounds."""
        dx = qkey[:, 0:1] - self._key_x[None]
        dy = qkey[:, 1:2] - self._key_y[None]
        return dx * dx + dy * dy

    def _exact(self, qxy: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """Exact distances: qxy (Qc, T, 2), idx (Qc, m) -> (Qc, m)."""
        return _reduce(qxy[:, None] - self._xy[idx], self.distance)

    def _search(self, qxy: torch.Tensor, k: int, cap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """k nearest with distance <= cap (per query); rows padded with (inf, -1). qxy (Qc, T, 2), cap (Qc,)."""
        n = self.num_entries
        qc = qxy.shape[0]
        lb_sq = self._bound_sq(self._key(qxy))  # (Qc, N)
        out_d = torch.full((qc, k), float("inf"))
        out_i = torch.full((qc, k), -1, dtype=torch.int64)
        todo = torch.arange(qc)
        m = min(n, max(2 * k, k + 32))
        while todo.numel():
            lb_rows = lb_sq[todo]
            if m >= n:
                cand = torch.arange(n).expand(todo.numel(), n)
                lb_next = torch.full((todo.numel(),), float("inf"))
            else:
                # m + 1 smallest bounds: the first m are candidates, the (m+1)-th bounds everything left out.
                lb_top, cand = torch.topk(lb_rows, m + 1, dim=1, largest=False, sorted=True)
                lb_next, cand = lb_top[:, m], cand[:, :m]
            d = self._exact(qxy[todo], cand)
            d, cand = _sort_by_dist_then_index(d, cand)
            kth = d[:, k - 1]
            thr = torch.minimum(kth, cap[todo])
            ok = torch.sqrt(lb_next) > thr + _BOUND_SLACK_M
            done = todo[ok]
            if done.numel():
                dk, ik = d[ok, :k], cand[ok, :k]
                keep = dk <= cap[done, None]
                out_d[done] = torch.where(keep, dk, torch.full_like(dk, float("inf")))
                out_i[done] = torch.where(keep, ik, torch.full_like(ik, -1))
            todo = todo[~ok]
            m = min(n, 4 * m)
        return out_d, out_i

    def _chunks(self, q: int) -> range:
        return range(0, q, max(1, _LB_BUDGET // self.num_entries))

    def knn(self, queries: np.ndarray | torch.Tensor, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest bank entries of every query.

        Args:
            queries: (Q, T, 3) poses with the bank's T.
            k: 1 <= k <= N.

        Returns:
            ``(dist (Q, k) float32, idx (Q, k) int64)``, each row ascending by distance, ties by lower index.
        """
        if not 1 <= k <= self.num_entries:
            raise ValueError(f"k={k} must be in [1, {self.num_entries}] (bank size)")
        qxy = _as_xy(queries, "queries", self.num_poses)
        dist = torch.empty((qxy.shape[0], k))
        idx = torch.empty((qxy.shape[0], k), dtype=torch.int64)
        step = self._chunks(qxy.shape[0]).step
        for s in range(0, qxy.shape[0], step):
            chunk = qxy[s:s + step]
            dist[s:s + step], idx[s:s + step] = self._search(chunk, k, torch.full((chunk.shape[0],), float("inf")))
        return dist.numpy(), idx.numpy()

    def radius(self, queries: np.ndarray | torch.Tensor, r: float | np.ndarray,
               max_results: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """All bank entries within distance ``r`` (inclusive) of every query.

        Args:
            queries: (Q, T, 3) poses with the bank's T.
            r: radius in m, a scalar or (Q,) per query.
            max_results: keep only the closest this many per query (exact: the closest, not any).

        Returns:
            One ``(dist (n_q,) float32, idx (n_q,) int64)`` per query, ascending by distance, ties by lower index.
        """
        qxy = _as_xy(queries, "queries", self.num_poses)
        nq = qxy.shape[0]
        radii = np.broadcast_to(np.asarray(r, dtype=np.float32), (nq,)).copy()
        if np.any(~np.isfinite(radii)) or np.any(radii < 0):
            raise ValueError("r must be finite and >= 0")
        if max_results is not None and max_results < 1:
            raise ValueError(f"max_results={max_results} must be >= 1")
        cap = torch.from_numpy(radii)
        out: list[tuple[np.ndarray, np.ndarray]] = []
        step = self._chunks(nq).step
        for s in range(0, nq, step):
            chunk, cap_c = qxy[s:s + step], cap[s:s + step]
            if max_results is not None and max_results < self.num_entries:
                d, i = self._search(chunk, max_results, cap_c)
                counts = (i >= 0).sum(dim=1)  # valid results are a prefix of each row
                d_np, i_np = d.numpy(), i.numpy()
                out.extend((d_np[j, :c].copy(), i_np[j, :c].copy()) for j, c in enumerate(counts.tolist()))
            else:
                out.extend(self._all_within(chunk, cap_c))
        return out

    def _all_within(self, qxy: torch.Tensor, cap: torch.Tensor) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every entry within cap: ragged candidate pairs from the bound, exact distances, grouped per query."""
        lb_sq = self._bound_sq(self._key(qxy))
        qi, bi = torch.nonzero(lb_sq <= ((cap + _BOUND_SLACK_M) ** 2)[:, None], as_tuple=True)
        t = self.num_poses
        d = torch.empty(qi.shape[0])
        step = max(1, _EXACT_BUDGET // (t * 2))
        for s in range(0, qi.shape[0], step):
            d[s:s + step] = _reduce(qxy[qi[s:s + step]] - self._xy[bi[s:s + step]], self.distance)
        keep = d <= cap[qi]
        qi_np, bi_np, d_np = qi[keep].numpy(), bi[keep].numpy(), d[keep].numpy()
        order = np.lexsort((bi_np, d_np, qi_np))
        qi_np, bi_np, d_np = qi_np[order], bi_np[order], d_np[order]
        bounds = np.searchsorted(qi_np, np.arange(qxy.shape[0] + 1))
        return [(d_np[a:b].copy(), bi_np[a:b].astype(np.int64)) for a, b in zip(bounds[:-1], bounds[1:])]
