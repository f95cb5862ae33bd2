"""Ego-vs-agent box collisions: compiled culling, python-fcl narrowphase, and NAVSIM's NC and TTC loops.

Box-box ``intersects`` (touching counts, as shapely's predicate in NAVSIM) is decided in three stages:

1. bounding-circle rejection and inscribed-circle acceptance (both certain, with a 1e-6 m safety margin);
2. a separating-axis rejection on the four box axes (certain, same margin), so FCL only sees pairs that overlap or
   come within the margin of touching (1 and 2: :func:`pipeline.pdm.kernels.box_precheck`);
3. every remaining pair goes to python-fcl: ``fcl.Box(length, width, h)`` with one height for every object, yaw-only
   rotation (quaternion ``[w, x, y, z]``), which reports exactly touching boxes as colliding.

NAVSIM's NC and TTC loops run over time steps (and TTC projection offsets) with a per-candidate ignore list. Their
semantics reduce to: every (candidate, agent) pair counts at most once, at its *first* contact while the candidate
is still scored (an at-fault contact with an agent ends NC, any TTC violation ends TTC; every other contact puts the
pair on the ignore list). So the loops here are event-driven: a windowed broadphase (candidate clusters, then
candidates, against swept agent boxes; :mod:`pipeline.pdm.kernels`) yields the (pair, step) entries whose bounding
circles meet; per time window, each pair's entries are resolved in step order -- FCL is called only on a pair's
earliest undecided entry, so FCL sees the same pairs as a step-by-step loop -- and the first contacts are classified
exactly as NAVSIM does.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Callable

import fcl
import numpy as np

from pipeline.pdm.geometry import FL, FR, EgoBoxes, box_corners, segment_intersects_box
from pipeline.pdm.kernels import BOX_HIT as _HIT
from pipeline.pdm.kernels import BOX_MISS as _MISS
from pipeline.pdm.kernels import BOX_UNDECIDED as _UNDECIDED
from pipeline.pdm.kernels import contact_entries, morton_codes, precheck_pairs, window_pairs

FCL_BOX_HEIGHT_M = 2.0  # one height for every box: the 3-D overlap is exactly the 2-D one
_MARGIN_M = 1e-6
STOPPED_SPEED_MPS = 0.05  # ego and track "stopped" in the collision classifier (errata: 0.05, not 5e-3)
TTC_STOPPED_SPEED_MPS = 5e-3  # TTC is skipped below this ego speed
AHEAD_DEG = 30.0
BEHIND_DEG = 150.0
TTC_OFFSETS = (0, 3, 6, 9)  # steps: np.arange(0, int(1.0 * 10), 3) in NAVSIM
WINDOW_STEPS = 8  # broadphase time window
CLUSTER = 32  # candidates per broadphase cluster
_QUICK_TOL_M = 1e-7  # extra gap of the trigonometry-free rejection (pipeline.pdm.kernels.box_precheck)
_DEEP_M = 1e-5  # overlap on every separating axis above which a pair is a certain contact without FCL


class FclNarrowphase:
    """Reusable python-fcl objects for box pairs; counts the calls it makes."""

    def __init__(self) -> None:
        self._geoms: dict[tuple[float, float, int], fcl.CollisionObject] = {}
        self._req = fcl.CollisionRequest()
        self.calls = 0

    def _obj(self, length: float, width: float, slot: int) -> fcl.CollisionObject:
        key = (length, width, slot)
        o = self._geoms.get(key)
        if o is None:
            o = fcl.CollisionObject(fcl.Box(length, width, FCL_BOX_HEIGHT_M), fcl.Transform())
            self._geoms[key] = o
        return o

    def collide(self, c1, yaw1, l1, w1, c2, yaw2, l2, w2) -> np.ndarray:
        """Exact verdicts for pair arrays (P,) with full lengths/widths; one FCL call per pair."""
        n = len(yaw1)
        out = np.zeros(n, bool)
        l1, w1 = np.broadcast_to(l1, (n,)), np.broadcast_to(w1, (n,))
        q1 = np.stack([np.cos(yaw1 / 2), np.zeros(n), np.zeros(n), np.sin(yaw1 / 2)], -1)
        q2 = np.stack([np.cos(yaw2 / 2), np.zeros(n), np.zeros(n), np.sin(yaw2 / 2)], -1)
        t1 = np.concatenate([c1, np.zeros((n, 1))], -1)
        t2 = np.concatenate([c2, np.zeros((n, 1))], -1)
        req, collide = self._req, fcl.collide
        # Quaternion and translation set directly on the objects: the same transforms as fcl.Transform(q, t), without
        # building an intermediate numpy array per pose.
        for i, (a1, b1, a2, b2, r1, r2) in enumerate(zip(l1.tolist(), w1.tolist(), l2.tolist(), w2.tolist(),
                                                          q1.tolist(), q2.tolist())):
            o1 = self._obj(a1, b1, 0)
            o2 = self._obj(a2, b2, 1)
            o1.setQuatRotation(r1)
            o1.setTranslation(t1[i])
            o2.setQuatRotation(r2)
            o2.setTranslation(t2[i])
            out[i] = collide(o1, o2, req) > 0
        self.calls += n
        return out


def boxes_intersect(c1: np.ndarray, yaw1: np.ndarray, hl1, hw1, c2: np.ndarray, yaw2: np.ndarray, hl2, hw2,
                    narrow: FclNarrowphase | None = None) -> np.ndarray:
    """Whether closed oriented boxes intersect (touching counts), pair arrays of length P; half sizes broadcast."""
    narrow = narrow or FclNarrowphase()
    p = len(yaw1)
    hl1, hw1 = np.broadcast_to(hl1, (p,)), np.broadcast_to(hw1, (p,))
    hl2, hw2 = np.broadcast_to(hl2, (p,)), np.broadcast_to(hw2, (p,))
    f = np.ascontiguousarray
    status = precheck_pairs(f(c1[:, 0], np.float64), f(c1[:, 1], np.float64), f(yaw1, np.float64), np.cos(yaw1),
                            np.sin(yaw1), f(hl1, np.float64), f(hw1, np.float64), f(c2[:, 0], np.float64),
                            f(c2[:, 1], np.float64), f(yaw2, np.float64), np.cos(yaw2), np.sin(yaw2),
                            f(hl2, np.float64), f(hw2, np.float64), _MARGIN_M, _QUICK_TOL_M, _DEEP_M, False)
    out = status == _HIT
    idx = np.nonzero(status == _UNDECIDED)[0]
    if idx.size:
        out[idx] = narrow.collide(c1[idx], yaw1[idx], 2 * hl1[idx], 2 * hw1[idx], c2[idx], yaw2[idx], 2 * hl2[idx],
                                  2 * hw2[idx])
    return out


@dataclass(frozen=True)
class AgentTracks:
    """Agents per 0.1 s frame in the scene frame (box centre). Invalid entries are never collided with.

    Attributes:
        center_xy: (F, N, 2); yaw: (F, N); half_length, half_width: (F, N); valid: (F, N) bool.
        is_agent_type: (N,) bool, vehicle/pedestrian/bicycle (NC 0) vs static object (NC 0.5).
        stopped: (N,) bool, NAVSIM's ``is_track_stopped`` on the first-seen object (static type or speed <= 0.05).
    """

    center_xy: np.ndarray
    yaw: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray
    valid: np.ndarray
    is_agent_type: np.ndarray
    stopped: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.valid.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.valid.shape[1])

    @cached_property
    def radius(self) -> np.ndarray:
        return np.hypot(self.half_length, self.half_width)

    @cached_property
    def live(self) -> np.ndarray:
        """Columns valid in at least one frame."""
        return np.flatnonzero(self.valid.any(axis=0))

    @cached_property
    def transposed(self) -> dict[str, np.ndarray]:
        """(L, F + pad) per live agent: centre, bounding radius and validity, frames padded with invalid entries so
        that window slices past the last frame need no clipping."""
        live, pad = self.live, WINDOW_STEPS + max(TTC_OFFSETS) + 1
        f = self.num_frames

        def tr(x, fill):
            out = np.full((live.size, f + pad), fill, dtype=x.dtype)
            out[:, :f] = x[:, live].T
            return out

        return {"cx": tr(self.center_xy[..., 0], 0.0), "cy": tr(self.center_xy[..., 1], 0.0),
                "r": tr(self.radius, 0.0), "valid": tr(self.valid, False), "yaw": tr(self.yaw, 0.0),
                "cos": tr(np.cos(self.yaw), 1.0), "sin": tr(np.sin(self.yaw), 0.0), "hl": tr(self.half_length, 0.0),
                "hw": tr(self.half_width, 0.0)}

    @cached_property
    def flat(self) -> dict[str, np.ndarray]:
        """Contiguous (F * N,) per-frame arrays for gathers at ``frame * N + agent``."""
        c = self.center_xy
        return {"cx": np.ascontiguousarray(c[..., 0]).ravel(), "cy": np.ascontiguousarray(c[..., 1]).ravel(),
                "yaw": self.yaw.ravel(), "cos": np.cos(self.yaw).ravel(), "sin": np.sin(self.yaw).ravel(),
                "hl": self.half_length.ravel(), "hw": self.half_width.ravel(), "r": self.radius.ravel(),
                "valid": self.valid.ravel()}

    def window_bounds(self, starts: np.ndarray, stop: int, extra_frames: int) -> tuple[np.ndarray, ...]:
        """Per window ``[w0, min(w0 + WINDOW_STEPS, stop) + extra_frames)`` and live agent: centre bounds expanded by
        the largest bounding radius in the window, (W, L) each (xmin, ymin, xmax, ymax); invalid: empty."""
        big = 1e18
        live = self.live
        v = self.valid[:, live]
        rad = np.where(v, self.radius[:, live], 0.0)
        c = self.center_xy[:, live]
        lo_x, lo_y = np.where(v, c[..., 0], big), np.where(v, c[..., 1], big)
        hi_x, hi_y = np.where(v, c[..., 0], -big), np.where(v, c[..., 1], -big)
        out = [np.empty((len(starts), len(live))) for _ in range(4)]
        for w, w0 in enumerate(starts.tolist()):
            fr = slice(w0, min(w0 + WINDOW_STEPS, stop) + extra_frames)
            r = rad[fr].max(0)
            out[0][w] = lo_x[fr].min(0) - r
            out[1][w] = lo_y[fr].min(0) - r
            out[2][w] = hi_x[fr].max(0) + r
            out[3][w] = hi_y[fr].max(0) + r
        return tuple(out)


def cluster_order(ego: EgoBoxes) -> np.ndarray:
    """Candidates sorted so that consecutive ones end close together (a Morton order of the final box centre, 4 m
    cells): clusters of consecutive candidates then have tight swept boxes."""
    x, y = np.ascontiguousarray(ego.cx[:, -1]), np.ascontiguousarray(ego.cy[:, -1])
    code = morton_codes(x, y, float(x.min()), float(y.min()), 4.0)
    return np.argsort(code, kind="stable")


def _window_pairs(lo_x, lo_y, hi_x, hi_y, steps: int, ego_r: float, agents: tuple[np.ndarray, ...],
                  order: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(window, candidate, live-agent index) of every pair whose swept boxes meet in a window, grouped by window.

    ``lo_*``/``hi_*`` (K, S): per step bounds of the queried ego box centres; ``agents``: live agents' window bounds.
    The candidate-level test is that of a dense (candidate x agent) check; clusters of :data:`CLUSTER` consecutive
    candidates of ``order`` are tested first with the exact union of their members' bounds.
    """
    starts = np.arange(0, steps, WINDOW_STEPS)
    emin_x = np.minimum.reduceat(lo_x[:, :steps], starts, axis=1) - ego_r - _MARGIN_M  # (K, W)
    emin_y = np.minimum.reduceat(lo_y[:, :steps], starts, axis=1) - ego_r - _MARGIN_M
    emax_x = np.maximum.reduceat(hi_x[:, :steps], starts, axis=1) + ego_r + _MARGIN_M
    emax_y = np.maximum.reduceat(hi_y[:, :steps], starts, axis=1) + ego_r + _MARGIN_M
    amin_x, amin_y, amax_x, amax_y = agents
    return window_pairs(np.ascontiguousarray(emin_x), np.ascontiguousarray(emin_y), np.ascontiguousarray(emax_x),
                        np.ascontiguousarray(emax_y), amin_x, amin_y, amax_x, amax_y, np.asarray(order, np.int64),
                        CLUSTER)


@dataclass
class _Entries:
    """(candidate, agent, step, frame) entries that may be contacts (bounding circles meet and no certain
    separation), with the queried ego centre and the certain part of the box test (HIT or UNDECIDED)."""

    k: np.ndarray
    n: np.ndarray  # scene agent column
    a: np.ndarray  # live agent index
    t: np.ndarray
    f: np.ndarray
    qx: np.ndarray
    qy: np.ndarray
    key: np.ndarray  # order of the entry within its pair: step (NC) or step * 4 + offset index (TTC)
    status: np.ndarray
    group: np.ndarray  # start offsets of the pairs' contiguous entry blocks (+ total at the end)


class _Scorer:
    """Shared state of one NC or TTC pass: the ego boxes, the agents' flat arrays, FCL and the consumed pairs."""

    def __init__(self, ego: EgoBoxes, tracks: AgentTracks, narrow: FclNarrowphase):
        self.ego, self.tracks, self.narrow = ego, tracks, narrow
        self.a = tracks.flat
        self.nn = tracks.num_agents
        self.kk, self.ss = ego.speed.shape
        self.ego_r = ego.radius
        self.found = np.zeros((self.kk, len(tracks.live)), bool)  # pair consumed (first contact happened)
        self.stop_key = np.full(self.kk, np.iinfo(np.int64).max)  # key of the candidate's end (NC 0 / TTC 0)

    def entries(self, k: np.ndarray, a: np.ndarray, t0: int, t1: int, offsets: tuple[int, ...],
                moving: np.ndarray | None, dir_x: np.ndarray | None, dir_y: np.ndarray | None) -> _Entries:
        """Window pairs (candidate ``k``, live agent ``a``) x steps ``t0 .. t1-1`` x ``offsets``: the entries with a
        valid frame whose bounding circles meet and whose boxes are not certainly apart, grouped by pair, in
        (step, offset) order (:func:`pipeline.pdm.kernels.contact_entries`)."""
        tp = self.tracks.transposed
        eg = self.ego
        projected = dir_x is not None and len(offsets) > 1
        none = np.zeros((1, 1))
        ints, xy = contact_entries(
            np.ascontiguousarray(k, np.int64), np.ascontiguousarray(a, np.int64), t0, t1,
            np.asarray(offsets, np.int64), projected, moving is not None, eg.cx, eg.cy, eg.yaw, eg.cos, eg.sin,
            dir_x if projected else none, dir_y if projected else none,
            moving if moving is not None else np.zeros((1, 1), bool), eg.half_length, eg.half_width, self.ego_r,
            tp["cx"], tp["cy"], tp["r"], tp["valid"], tp["yaw"], tp["cos"], tp["sin"], tp["hl"], tp["hw"],
            _MARGIN_M, _QUICK_TOL_M, _DEEP_M)
        p, t, oi, status = np.ascontiguousarray(ints.T)
        qx, qy = np.ascontiguousarray(xy.T)
        status = status.astype(np.int8)
        change = np.flatnonzero(p[1:] != p[:-1]) + 1
        grp = np.concatenate([[0], change, [p.size]]).astype(np.int64) if p.size else np.zeros(1, np.int64)
        ap = a[p]
        return _Entries(k[p], self.tracks.live[ap], ap, t, t + np.asarray(offsets, np.int64)[oi], qx, qy,
                        t * len(offsets) + oi, status, grp)

    def fcl(self, e: _Entries, idx: np.ndarray) -> np.ndarray:
        a, eg = self.a, self.ego
        fn = e.f[idx] * self.nn + e.n[idx]
        kt = e.k[idx] * self.ss + e.t[idx]
        ones = np.ones(idx.size)
        return self.narrow.collide(np.stack([e.qx[idx], e.qy[idx]], -1), eg.yaw.ravel()[kt],
                                   2 * (eg.half_length * ones), 2 * (eg.half_width * ones),
                                   np.stack([a["cx"][fn], a["cy"][fn]], -1), a["yaw"][fn], 2 * a["hl"][fn],
                                   2 * a["hw"][fn])

    def resolve(self, e: _Entries, classify: Callable[[_Entries, np.ndarray], tuple[np.ndarray, dict]]
                ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, dict]]:
        """First contact of each pair in ``e`` (entries grouped by pair, in key order) while its candidate is still
        scored, as (candidate, agent, step, fields) arrays; ``classify(e, idx)`` returns (ends the candidate?,
        fields) for first-contact entries ``idx``."""
        out: list[tuple[np.ndarray, np.ndarray, np.ndarray, dict]] = []
        if e.k.size == 0:
            return out
        status = e.status
        gs, ge = e.group[:-1], e.group[1:]
        cur = gs.copy()
        act = np.arange(gs.size)
        first_key = np.empty(self.kk, np.int64)
        while act.size:
            idx = cur[act]
            live = e.key[idx] <= self.stop_key[e.k[idx]]
            act, idx = act[live], idx[live]
            # Step order per candidate: only each candidate's earliest pending entries, so that a contact that ends
            # the candidate is known before its later entries would call FCL.
            kq, keyq = e.k[idx], e.key[idx]
            first_key[kq] = np.iinfo(np.int64).max
            np.minimum.at(first_key, kq, keyq)
            now = keyq == first_key[kq]
            wait = act[~now]
            act, idx = act[now], idx[now]
            und = np.nonzero(status[idx] == _UNDECIDED)[0]
            if und.size:
                hit = self.fcl(e, idx[und])
                status[idx[und]] = np.where(hit, _HIT, _MISS)
            st = status[idx]
            hit = st == _HIT
            if hit.any():
                hi = idx[hit]
                stop, fields = classify(e, hi)
                self.found[e.k[hi], e.a[hi]] = True
                sk, skey = e.k[hi[stop]], e.key[hi[stop]]
                np.minimum.at(self.stop_key, sk, skey)
                out.append((e.k[hi], e.n[hi], e.t[hi], fields | {"stop": stop}))
            nxt = ~hit & (st == _MISS)
            # a missed entry: the pair's next entry (if any) is tried in the next round
            act = act[nxt]
            cur[act] += 1
            act = np.concatenate([wait, act[cur[act] < ge[act]]])
        return out


@dataclass
class CollisionResult:
    """Outputs of the NC loop, per candidate."""

    nc: np.ndarray  # (K,) {0, 0.5, 1}
    step: np.ndarray  # (K,) first at-fault step, inf = none
    agent: np.ndarray  # (K,) agent index of the first at-fault collision, -1 = none


def no_at_fault_collision(ego: EgoBoxes, tracks: AgentTracks, non_drivable: np.ndarray,
                          multiple_lanes: Callable[[np.ndarray, np.ndarray], np.ndarray],
                          narrow: FclNarrowphase, order: np.ndarray | None = None) -> CollisionResult:
    """NAVSIM's ``_calculate_no_at_fault_collision`` for K candidates over S = 41 steps.

    ``non_drivable`` (K, S) bool; ``multiple_lanes(k, t)`` evaluates the MULTIPLE_LANES flag lazily for pair arrays
    (only lateral contacts need it). ``order``: the candidates' :func:`cluster_order`, when the caller has it.
    """
    kk, ss = ego.speed.shape
    nc = np.ones(kk)
    step = np.full(kk, np.inf)
    agent = np.full(kk, -1, np.int64)
    steps = max(0, min(ss, tracks.num_frames))
    if steps == 0 or tracks.live.size == 0 or kk == 0:
        return CollisionResult(nc=nc, step=step, agent=agent)
    sc = _Scorer(ego, tracks, narrow)
    a = tracks.flat
    behind_rad = np.deg2rad(BEHIND_DEG)

    def classify(e: _Entries, idx: np.ndarray) -> tuple[np.ndarray, dict]:
        k, n, t = e.k[idx], e.n[idx], e.t[idx]
        kt = k * ss + t
        fn = t * sc.nn + n
        ego_stopped = ego.speed.ravel()[kt] <= STOPPED_SPEED_MPS
        track_stopped = tracks.stopped[n]
        ang = _relative_angle(ego, kt, a["cx"][fn], a["cy"][fn])
        with np.errstate(invalid="ignore"):
            behind = ang > behind_rad
        abox = box_corners(np.stack([a["cx"][fn], a["cy"][fn]], -1), a["yaw"][fn], a["hl"][fn], a["hw"][fn])
        corners = ego.corners_at(k, t)
        front = segment_intersects_box(corners[:, FL], corners[:, FR], abox)
        at_fault = ~ego_stopped & (track_stopped | (~behind & front))
        lateral = ~ego_stopped & ~track_stopped & ~behind & ~front
        if lateral.any():
            li = np.nonzero(lateral)[0]
            bad = non_drivable[k[li], t[li]] | multiple_lanes(k[li], t[li])
            at_fault[li[bad]] = True
        val = np.where(tracks.is_agent_type[n], 0.0, 0.5)
        return at_fault & (val == 0.0), {"at_fault": at_fault, "val": val}

    starts = np.arange(0, steps, WINDOW_STEPS)
    order = cluster_order(ego) if order is None else order
    w, wk, wa = _window_pairs(ego.cx, ego.cy, ego.cx, ego.cy, steps, sc.ego_r, tracks.window_bounds(starts, steps, 0),
                              order)
    bounds = np.searchsorted(w, np.arange(len(starts) + 1))
    events = []
    for wi, t0 in enumerate(starts.tolist()):
        pk, pa = wk[bounds[wi]:bounds[wi + 1]], wa[bounds[wi]:bounds[wi + 1]]
        keep = ~sc.found[pk, pa] & (sc.stop_key[pk] >= t0)
        ent = sc.entries(pk[keep], pa[keep], t0, min(t0 + WINDOW_STEPS, steps), (0,), None, None, None)
        events += sc.resolve(ent, classify)
    if events:
        k = np.concatenate([ev[0] for ev in events])
        n = np.concatenate([ev[1] for ev in events])
        t = np.concatenate([ev[2] for ev in events])
        fault = np.concatenate([ev[3]["at_fault"] for ev in events])
        val = np.concatenate([ev[3]["val"] for ev in events])
        # Only contacts while the candidate was still scored: up to (and including) its first NC-0 step.
        eff = fault & (t <= sc.stop_key[k])
        k, n, t, val = k[eff], n[eff], t[eff], val[eff]
        if k.size:
            np.minimum.at(step, k, t.astype(np.float64))
            np.minimum.at(nc, k, val)
            # The recorded agent: at the first at-fault step, the lowest NC value, then the lowest agent index.
            first = t == step[k]
            fk, fn, fv = k[first], n[first], val[first]
            o = np.lexsort((fn, fv, fk))
            fk, fn = fk[o], fn[o]
            head = np.ones(fk.size, bool)
            head[1:] = fk[1:] != fk[:-1]
            agent[fk[head]] = fn[head]
    return CollisionResult(nc=nc, step=step, agent=agent)


def _relative_angle(ego: EgoBoxes, kt: np.ndarray, agent_x: np.ndarray, agent_y: np.ndarray) -> np.ndarray:
    """:func:`pipeline.pdm.geometry.relative_angle_rad` from the rear axle of flat (candidate, step) indices."""
    v0 = agent_x - ego.x.ravel()[kt]
    v1 = agent_y - ego.y.ravel()[kt]
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.sqrt(v0 * v0 + v1 * v1)
        dot = ego.cos.ravel()[kt] * (v0 / n) + ego.sin.ravel()[kt] * (v1 / n)
        return np.arccos(dot)


def time_to_collision(ego: EgoBoxes, tracks: AgentTracks, num_steps: int, non_drivable: np.ndarray,
                      multiple_lanes: Callable[[np.ndarray, np.ndarray], np.ndarray],
                      rear_in_intersection: Callable[[np.ndarray, np.ndarray], np.ndarray],
                      narrow: FclNarrowphase, order: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NAVSIM's ``_calculate_ttc``: returns (ttc (K,) {0, 1}, first violating step (K,), inf = none, and the agent
    column of that violation (K,), -1 = none: the first in (step, offset) order; several agents at the same step and
    offset, which NAVSIM orders by its STRtree, give the lowest column).

    Ego steps ``0 .. num_steps-1`` (v1: 41, v2: 32); each ego box is translated (not rotated) by speed * dt along its
    heading for dt = 0, 0.3, 0.6, 0.9 s and checked against the agents at frame ``t + offset``. ``order``: the
    candidates' :func:`cluster_order`, when the caller has it.
    """
    kk, ss = ego.speed.shape
    ttc = np.ones(kk)
    step = np.full(kk, np.inf)
    agent = np.full(kk, -1, np.int64)
    steps = max(0, min(num_steps, ss, tracks.num_frames))
    if steps == 0 or tracks.live.size == 0 or kk == 0:
        return ttc, step, agent
    sc = _Scorer(ego, tracks, narrow)
    a = tracks.flat
    dir_x, dir_y = ego.cos * ego.speed, ego.sin * ego.speed  # m/s along the heading
    moving = ego.speed >= TTC_STOPPED_SPEED_MPS
    ahead_rad, behind_rad = np.deg2rad(AHEAD_DEG), np.deg2rad(BEHIND_DEG)
    n_off = len(TTC_OFFSETS)

    def classify(e: _Entries, idx: np.ndarray) -> tuple[np.ndarray, dict]:
        k, n, t, f = e.k[idx], e.n[idx], e.t[idx], e.f[idx]
        fn = f * sc.nn + n
        ang = _relative_angle(ego, k * ss + t, a["cx"][fn], a["cy"][fn])
        with np.errstate(invalid="ignore"):
            ahead = ang < ahead_rad
            behind = ang > behind_rad
        viol = ahead.copy()
        rest = np.nonzero(~ahead & ~behind)[0]
        if rest.size:
            kr, tr = k[rest], t[rest]
            area = non_drivable[kr, tr] | multiple_lanes(kr, tr) | rear_in_intersection(kr, tr)
            viol[rest[area]] = True
        return viol, {"key": e.key[idx]}

    # The projection is linear in the offset: the box spanned by offsets 0 and max bounds all of them.
    far_x = ego.cx[:, :steps] + dir_x[:, :steps] * (max(TTC_OFFSETS) * 0.1)
    far_y = ego.cy[:, :steps] + dir_y[:, :steps] * (max(TTC_OFFSETS) * 0.1)
    starts = np.arange(0, steps, WINDOW_STEPS)
    order = cluster_order(ego) if order is None else order
    w, wk, wa = _window_pairs(np.minimum(ego.cx[:, :steps], far_x), np.minimum(ego.cy[:, :steps], far_y),
                              np.maximum(ego.cx[:, :steps], far_x), np.maximum(ego.cy[:, :steps], far_y), steps,
                              sc.ego_r, tracks.window_bounds(starts, steps, max(TTC_OFFSETS)), order)
    bounds = np.searchsorted(w, np.arange(len(starts) + 1))
    found_k: list[np.ndarray] = []
    found_n: list[np.ndarray] = []
    found_key: list[np.ndarray] = []
    for wi, t0 in enumerate(starts.tolist()):
        pk, pa = wk[bounds[wi]:bounds[wi + 1]], wa[bounds[wi]:bounds[wi + 1]]
        keep = ~sc.found[pk, pa] & (sc.stop_key[pk] >= t0 * n_off)
        ent = sc.entries(pk[keep], pa[keep], t0, min(t0 + WINDOW_STEPS, steps), TTC_OFFSETS, moving, dir_x, dir_y)
        for k, n, t, f in sc.resolve(ent, classify):
            stop = f["stop"]
            np.minimum.at(step, k[stop], t[stop].astype(np.float64))
            found_k.append(k[stop])
            found_n.append(n[stop])
            found_key.append(f["key"][stop])
    ttc[np.isfinite(step)] = 0.0
    fk = np.concatenate(found_k) if found_k else np.zeros(0, np.int64)
    if fk.size:  # per candidate, its violation with the smallest (step, offset) key, then the lowest column
        fn, fkey = np.concatenate(found_n), np.concatenate(found_key)
        order = np.lexsort((fn, fkey, fk))
        first = np.concatenate([[True], fk[order][1:] != fk[order][:-1]])
        agent[fk[order][first]] = fn[order][first]
    return ttc, step, agent
