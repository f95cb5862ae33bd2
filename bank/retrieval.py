"""Exact nearest-neighbour and radius retrieval of trajectories under named displacement distances.

Distances between two trajectories ``a, b`` of T poses (xy only, metres; yaw is ignored):

* ``"ade"``: average displacement, ``mean_t ||a_t - b_t||``;
* ``"fde"``: final displacement, ``||a_T-1 - b_T-1||``;
* ``"max"``: maximum displacement, ``max_t ||a_t - b_t||``.

:class:`Retriever` answers k-nearest and radius queries exactly (same result as brute force, ties broken by the lower
bank index) and prunes with a lower bound on a 2-D *key* of each trajectory:

* ``ade >= ||mean_t a_t - mean_t b_t||`` (triangle inequality on the sum of displacement vectors), key = mean position;
* ``fde`` and ``max >= ||a_T-1 - b_T-1||``, key = final position.

The bank is reordered along a Morton (Z-order) curve of the keys and cut into blocks of ``block_size`` entries with the
bounding box of their keys. For a chunk of queries, the distance from the query key to every box lower-bounds every
member; the ``m`` boxes with the smallest bound are opened and their members get exact distances. A query is done when
the (m+1)-th box bound exceeds its k-th distance (or its radius); the others retry with 4x more boxes, up to the whole
bank. All work is batched torch on CPU (float32); no Python loop runs per query or per entry.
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
_LB_BUDGET: Final[int] = 1 << 22  # elements of the (queries x blocks) bound matrix per chunk (16 MiB float32)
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


def _planes_distance(dx: torch.Tensor, dy: torch.Tensor, distance: str) -> torch.Tensor:
    """(..., T) x and y displacements (overwritten) -> (...) distance.

    Separate multiply and add (no fused multiply-add) so that every code path rounds identically: the pruned search
    and brute force give bit-identical distances, and ties stay ties.
    """
    norms = dx.mul_(dx).add_(dy.mul_(dy)).sqrt_()
    if distance == "fde":
        return norms[..., -1]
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
    bx, by = b[..., 0].contiguous(), b[..., 1].contiguous()
    step = max(1, _EXACT_BUDGET // max(1, n * t * 2))
    for s in range(0, q.shape[0], step):
        qs = q[s:s + step]
        dx = bx[None] - qs[:, None, :, 0]
        dy = by[None] - qs[:, None, :, 1]
        out[s:s + step] = _planes_distance(dx, dy, distance)
    return out.numpy()


def _smallest_by_dist_then_index(dist: torch.Tensor, idx: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k smallest of each row by (distance, index), ascending: one topk on a packed int64 key.

    For non-negative float32 the bit pattern read as int32 is monotone in the value, so ``bits << 32 | index`` orders
    by distance first and index second (indices < 2**31).
    """
    key = (dist.contiguous().view(torch.int32).to(torch.int64) << 32) | idx
    key = torch.topk(key, k, dim=-1, largest=False, sorted=True).values
    return (key >> 32).to(torch.int32).view(torch.float32), key & 0xFFFFFFFF


def _sort_flat(q: torch.Tensor, d: torch.Tensor, i: torch.Tensor,
               idx_bits: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sort flat (query, distance, index) triples by query, then distance, then index, with one sort.

    Packs ``q << (31 + idx_bits) | float32 bits of d << idx_bits | i`` into an int64 (non-negative float32 bit patterns
    are monotone and fit 31 bits); needs ``i < 2**idx_bits`` and ``q < 2**(32 - idx_bits)``.
    """
    dbits = d.contiguous().view(torch.int32).to(torch.int64)
    key = torch.sort((q << (31 + idx_bits)) | (dbits << idx_bits) | i).values
    mask = (1 << idx_bits) - 1
    return key >> (31 + idx_bits), ((key >> idx_bits) & 0x7FFFFFFF).to(torch.int32).view(torch.float32), key & mask


def _morton_order(key: np.ndarray) -> np.ndarray:
    """Stable order of (N, 2) points along a Z-order curve (16 bits per axis over their bounding box)."""
    lo, hi = key.min(axis=0), key.max(axis=0)
    q = ((key - lo) / np.maximum(hi - lo, 1e-9) * 65535.0).astype(np.uint64)

    def spread(v: np.ndarray) -> np.ndarray:  # insert a zero bit between the 16 low bits
        v = (v | (v << np.uint64(8))) & np.uint64(0x00FF00FF)
        v = (v | (v << np.uint64(4))) & np.uint64(0x0F0F0F0F)
        v = (v | (v << np.uint64(2))) & np.uint64(0x33333333)
        return (v | (v << np.uint64(1))) & np.uint64(0x55555555)

    code = spread(q[:, 0]) | (spread(q[:, 1]) << np.uint64(1))
    return np.argsort(code, kind="stable")


class Retriever:
    """Exact k-nearest / radius retrieval over a fixed bank of trajectories.

    Exact duplicates (identical xy at every pose, e.g. the many all-zero futures of a stopped ego) are indexed once
    and expanded to their bank indices after the search, so a query near them costs no more than any other.

    Args:
        bank_poses: (N, T, 3) poses (e.g. ``TrajectoryBank.poses``; a memmap is copied once into RAM, xy only).
        distance: one of :data:`DISTANCES`.
        block_size: entries per pruning block (speed only; results do not depend on it).
    """

    def __init__(self, bank_poses: np.ndarray | torch.Tensor, distance: str = "ade", block_size: int = 32) -> None:
        self.distance = _check_distance(distance)
        xy_all = _as_xy(bank_poses, "bank_poses")  # (N, T, 2)
        if xy_all.shape[0] == 0:
            raise ValueError("bank_poses: empty bank")
        if block_size < 1:
            raise ValueError(f"block_size={block_size} must be >= 1")
        n, t = int(xy_all.shape[0]), int(xy_all.shape[1])
        self.num_entries, self.num_poses, self._bs = n, t, int(block_size)
        self._idx_bits = max(1, n.bit_length())  # for the packed sort keys of _sort_flat
        if self._idx_bits > 31:
            raise ValueError(f"bank_poses: {n} entries is more than this index supports (2**31 - 1)")

        # Group exact duplicates; unique u is numbered by its lowest bank index, so unique order = index order of
        # representatives and ties between uniques break like ties between bank entries.
        flat = xy_all.numpy().reshape(n, -1)
        _, first, inverse, counts = np.unique(flat, axis=0, return_index=True, return_inverse=True,
                                              return_counts=True)
        by_first = np.argsort(first, kind="stable")
        rank = np.empty_like(by_first)
        rank[by_first] = np.arange(by_first.size)
        uid = rank[inverse.reshape(-1)]
        self._dedup = by_first.size < n
        self._counts = torch.from_numpy(counts[by_first].astype(np.int64))  # (U,)
        self._members = torch.from_numpy(np.argsort(uid, kind="stable").astype(np.int64))  # (N,) grouped, ascending
        self._starts = torch.cumsum(self._counts, 0) - self._counts  # (U,) offsets into _members
        xy = xy_all[torch.from_numpy(first[by_first].astype(np.int64))]  # (U, T, 2)
        self.num_unique = u = int(xy.shape[0])

        key = self._key(xy)
        order = torch.from_numpy(_morton_order(key.numpy()))
        nb = -(-u // self._bs)
        pad = nb * self._bs - u
        self._nb = nb
        # Sorted and padded copies: padding has infinite coordinates (infinite distance) and ids >= U.
        xy_s = torch.cat([xy[order], torch.full((pad, t, 2), float("inf"))])  # (NB*B, T, 2)
        self._x, self._y = xy_s[..., 0].contiguous(), xy_s[..., 1].contiguous()  # (NB*B, T) each
        self._x_end, self._y_end = self._x[:, -1:].contiguous(), self._y[:, -1:].contiguous()  # (NB*B, 1)
        self._orig = torch.cat([order, torch.arange(u, u + pad)])  # sorted position -> unique id
        ks = key[order]
        ks = torch.cat([ks, ks[-1:].expand(pad, 2)]).reshape(nb, self._bs, 2)  # pad boxes with a real member
        self._box_lo = ks.amin(dim=1)  # (NB, 2)
        self._box_hi = ks.amax(dim=1)

    def __len__(self) -> int:
        return self.num_entries

    def _key(self, xy: torch.Tensor) -> torch.Tensor:
        return xy.mean(dim=1) if self.distance == "ade" else xy[:, -1].contiguous()

    def _box_bound_sq(self, qkey: torch.Tensor) -> torch.Tensor:
        """(Qc, 2) query keys -> (Qc, NB) squared distance from each key to each block's key box."""
        below = (self._box_lo[None] - qkey[:, None]).clamp_(min=0.0)
        above = (qkey[:, None] - self._box_hi[None]).clamp_(min=0.0)
        gap = below.add_(above)
        return gap.mul_(gap).sum(dim=-1)

    def _open(self, qxy: torch.Tensor, blocks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact distances to all members of the given blocks.

        qxy (Qc, T, 2), blocks (Qc, mb) -> distances and unique ids, (Qc, mb*B) each.
        """
        pos = (blocks[..., None] * self._bs + torch.arange(self._bs)).reshape(blocks.shape[0], -1)
        if self.distance == "fde":  # only the final pose matters
            dx = self._x_end[pos].sub_(qxy[:, None, -1:, 0])
            dy = self._y_end[pos].sub_(qxy[:, None, -1:, 1])
        else:
            dx = self._x[pos].sub_(qxy[:, None, :, 0])
            dy = self._y[pos].sub_(qxy[:, None, :, 1])
        return _planes_distance(dx, dy, self.distance), self._orig[pos]

    def _search(self, qxy: torch.Tensor, k: int, cap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """k nearest *uniques* with distance <= cap; rows padded with (inf, -1). qxy (Qc, T, 2), cap (Qc,), k <= U."""
        qc, nb, bs = qxy.shape[0], self._nb, self._bs
        bound_sq = self._box_bound_sq(self._key(qxy))  # (Qc, NB)
        out_d = torch.full((qc, k), float("inf"))
        out_i = torch.full((qc, k), -1, dtype=torch.int64)
        todo = torch.arange(qc)
        mb = min(nb, -(-k // bs) + 2)
        while todo.numel():
            sub = max(1, _EXACT_BUDGET // (mb * bs * self.num_poses * 2))  # bound the (q, mb*B, T, 2) tensor
            still = []
            for s in range(0, todo.numel(), sub):
                rows = todo[s:s + sub]
                if mb >= nb:
                    blocks = torch.arange(nb).expand(rows.numel(), nb)
                    next_sq = torch.full((rows.numel(),), float("inf"))
                else:
                    # mb + 1 smallest box bounds: the first mb boxes are opened, the next bounds all the others.
                    vals, blocks = torch.topk(bound_sq[rows], mb + 1, dim=1, largest=False, sorted=True)
                    next_sq, blocks = vals[:, mb], blocks[:, :mb]
                d, idx = _smallest_by_dist_then_index(*self._open(qxy[rows], blocks), k)
                thr = torch.minimum(d[:, k - 1], cap[rows])
                ok = next_sq > (thr + _BOUND_SLACK_M) ** 2
                done = rows[ok]
                if done.numel():
                    dk, ik = d[ok], idx[ok]
                    keep = dk <= cap[done, None]
                    out_d[done] = torch.where(keep, dk, torch.full_like(dk, float("inf")))
                    out_i[done] = torch.where(keep, ik, torch.full_like(ik, -1))
                still.append(rows[~ok])
            todo = torch.cat(still)
            mb = min(nb, 4 * mb)
        return out_d, out_i

    def _chunk_size(self) -> int:
        return min(max(1, _LB_BUDGET // self._nb), 1 << (32 - self._idx_bits))

    def _within(self, qxy: torch.Tensor, cap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every unique within cap, as flat (query, distance, unique id) tensors, query ascending.

        Sorted by query, distance, id unless duplicates exist (then :meth:`_expand` sorts the expanded triples).
        """
        bound_sq = self._box_bound_sq(self._key(qxy))
        qi, blk = torch.nonzero(bound_sq <= ((cap + _BOUND_SLACK_M) ** 2)[:, None], as_tuple=True)
        sub = max(1, _EXACT_BUDGET // (self._bs * self.num_poses * 2))
        parts_q, parts_d, parts_i = [torch.zeros(0, dtype=torch.int64)], [torch.zeros(0)], [
            torch.zeros(0, dtype=torch.int64)]
        for s in range(0, qi.numel(), sub):
            q_s = qi[s:s + sub]
            d, idx = self._open(qxy[q_s], blk[s:s + sub, None])  # (P, B)
            keep = (d <= cap[q_s, None]) & (idx < self.num_unique)  # padding is at inf, which an inf cap admits
            parts_q.append(q_s[:, None].expand_as(d)[keep])
            parts_d.append(d[keep])
            parts_i.append(idx[keep])
        q, d, i = torch.cat(parts_q), torch.cat(parts_d), torch.cat(parts_i)
        return (q, d, i) if self._dedup else _sort_flat(q, d, i, self._idx_bits)

    def _expand(self, q: torch.Tensor, d: torch.Tensor, u: torch.Tensor,
                limit: int | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Flat sorted (query, distance, unique id) -> flat sorted (query, distance, bank index).

        At most ``limit`` members per unique are kept (the lowest indices), which is all a top-``limit`` can use.
        """
        if not self._dedup:
            return q, d, u  # unique ids are bank indices
        cnt = self._counts[u] if limit is None else self._counts[u].clamp(max=limit)
        total = int(cnt.sum())
        within = torch.arange(total) - torch.repeat_interleave(torch.cumsum(cnt, 0) - cnt, cnt)
        idx = self._members[torch.repeat_interleave(self._starts[u], cnt) + within]
        return _sort_flat(torch.repeat_interleave(q, cnt), torch.repeat_interleave(d, cnt), idx, self._idx_bits)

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
        nq = qxy.shape[0]
        dist = torch.empty((nq, k))
        idx = torch.empty((nq, k), dtype=torch.int64)
        step = self._chunk_size()
        for s in range(0, nq, step):
            chunk = qxy[s:s + step]
            qc = chunk.shape[0]
            inf = torch.full((qc,), float("inf"))
            if not self._dedup:
                dist[s:s + step], idx[s:s + step] = self._search(chunk, k, inf)
                continue
            # The k-th nearest unique bounds the k-th nearest entry; every unique up to it (ties included) can
            # contribute, each with its lowest-index members.
            ku = min(k, self.num_unique)
            tau = self._search(chunk, ku, inf)[0][:, -1] if ku == k else inf
            q, d, i = self._expand(*self._within(chunk, tau), limit=k)
            first = torch.searchsorted(q, torch.arange(qc))
            take = first[:, None] + torch.arange(k)
            dist[s:s + step], idx[s:s + step] = d[take], i[take]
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
        try:
            radii = np.broadcast_to(np.asarray(r, dtype=np.float32), (nq,)).copy()
        except ValueError as e:
            raise ValueError(f"r: expected a scalar or shape ({nq},), got {np.shape(r)}") from e
        if np.any(~np.isfinite(radii)) or np.any(radii < 0):
            raise ValueError("r must be finite and >= 0")
        if max_results is not None and max_results < 1:
            raise ValueError(f"max_results={max_results} must be >= 1")
        cap = torch.from_numpy(radii)
        out: list[tuple[np.ndarray, np.ndarray]] = []
        step = self._chunk_size()
        for s in range(0, nq, step):
            # Everything within r, then the closest max_results: exact, and cheaper than a k-nearest search with a
            # large k because radii are small next to the bank's spread.
            chunk = qxy[s:s + step]
            q, d, i = self._expand(*self._within(chunk, cap[s:s + step]), limit=max_results)
            q_np, d_np, i_np = q.numpy(), d.numpy(), i.numpy()
            bounds = np.searchsorted(q_np, np.arange(chunk.shape[0] + 1))
            out.extend((d_np[a:b][:max_results].copy(), i_np[a:b][:max_results].copy())
                       for a, b in zip(bounds[:-1], bounds[1:]))
        return out
