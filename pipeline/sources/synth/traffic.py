"""Traffic simulation in a synthetic map's local frame: IDM path followers, pedestrians and static objects.

Every mover follows a precomputed path (uniform ``DS_M`` stations). Each 0.1 s step:

* **leads**: every other object's box centre is projected onto the next ``LOOKAHEAD_M`` of each follower's path; an
  object within the follower's half width plus the object's half extent across the path (plus a margin, larger for
  pedestrians on the road so vehicles stop before they enter the lane) is a lead at the along-path gap;
* **junction reservations**: a vehicle whose path uses a junction connector requests it when close to the stop
  line; it is granted first-come-first-served when no holder uses a conflicting connector, otherwise it stops at the
  line. This keeps crossing and merging movements apart without traffic lights;
* **IDM** (intelligent driver model) on the nearest lead or stop gives the acceleration;
* **pedestrians** wait at a kerb until every approaching vehicle could stop comfortably, then cross without stopping.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from pipeline.sources.synth.maps import SynthMap, offset_polyline, resample_polyline
from pipeline.types import DrivingCommand

DS_M = 0.5  # path station spacing
LOOKAHEAD_M = 80.0
WINDOW = int(LOOKAHEAD_M / DS_M)
WINDOW_STRIDE = 2  # lead search resolution: every 1 m
STOP_LINE_BACK_M = 6.5  # stop line distance before the junction box edge (outside the crosswalk)
LEAD_MARGIN_M = 0.3
PED_ROAD_MARGIN_M = 2.0  # extra lateral margin for pedestrians that are crossing
A_LAT_MAX_MPS2 = 2.0
B_PROFILE_MPS2 = 1.5  # deceleration used to slow down before curves
MIN_PROFILE_SPEED_MPS = 3.0
A_MIN_MPS2 = -9.0


class Kind(IntEnum):
    VEHICLE = 0  # IDM path follower (cars, trucks, cyclists, ego)
    PEDESTRIAN = 1
    STATIC = 2


class PedState(IntEnum):
    WAITING = 0
    WALKING = 1
    DONE = 2


@dataclass
class Path:
    """A driveable path sampled every :data:`DS_M` metres.

    Attributes:
        xy: (P, 2) positions; yaw_rad: (P,); cmd: (P,) int8 :class:`DrivingCommand` per station (LEFT/RIGHT on turn
        connectors and lane changes); conn: (P,) int16 index into ``SynthMap.connectors`` or -1; lanes: the internal
        lane ids it follows.
    """

    xy: np.ndarray
    yaw_rad: np.ndarray
    cmd: np.ndarray
    conn: np.ndarray
    lanes: tuple[str, ...] = ()

    @property
    def length_m(self) -> float:
        return (len(self.xy) - 1) * DS_M

    def speed_profile(self, v_des_mps: float) -> np.ndarray:
        """(P,) speed limit: ``v_des`` capped by lateral acceleration on curves, reachable by braking at
        :data:`B_PROFILE_MPS2` (``v_i^2 <= min_j (v_j^2 + 2 b (s_j - s_i))``, a reverse cumulative minimum)."""
        dyaw = np.diff(np.unwrap(self.yaw_rad))
        kappa = np.abs(np.concatenate([dyaw, [0.0]])) / DS_M
        kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")
        v_curve = np.minimum(v_des_mps, np.sqrt(A_LAT_MAX_MPS2 / np.maximum(kappa, 1e-6)))
        s = np.arange(len(v_curve)) * DS_M
        q = v_curve**2 + 2 * B_PROFILE_MPS2 * s
        q_min = np.minimum.accumulate(q[::-1])[::-1]
        return np.maximum(np.sqrt(np.maximum(q_min - 2 * B_PROFILE_MPS2 * s, 0.0)), min(MIN_PROFILE_SPEED_MPS,
                                                                                      v_des_mps))


def path_from_xy(xy: np.ndarray, tags_cmd: np.ndarray, tags_conn: np.ndarray, lanes: tuple[str, ...] = ()) -> Path:
    pts, tags = resample_polyline(xy, DS_M, np.stack([tags_cmd, tags_conn], axis=1).astype(np.int64))
    d = np.diff(pts, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    yaw = np.concatenate([yaw, yaw[-1:]])
    return Path(xy=pts, yaw_rad=yaw, cmd=tags[:, 0].astype(np.int8), conn=tags[:, 1].astype(np.int16), lanes=lanes)


def lane_path(sm: SynthMap, lane_ids: list[str] | tuple[str, ...], start_s_m: float = 0.0,
              lateral_offset_m: float = 0.0) -> Path:
    """Path along consecutive internal lanes from ``start_s_m`` on the first, shifted ``lateral_offset_m`` left."""
    pieces, cmds, conns = [], [], []
    for k, lid in enumerate(lane_ids):
        lp = sm.lanes[lid]
        c = lp.center if lateral_offset_m == 0.0 else offset_polyline(lp.center, lateral_offset_m)
        if k > 0:
            c = c[1:]
        pieces.append(c)
        cmd = {"left": DrivingCommand.LEFT, "right": DrivingCommand.RIGHT}.get(lp.movement, DrivingCommand.STRAIGHT)
        cmds.append(np.full(len(c), int(cmd)))
        conns.append(np.full(len(c), sm.connectors.index(lid) if lid in sm.connectors else -1))
    path = path_from_xy(np.concatenate(pieces), np.concatenate(cmds), np.concatenate(conns), tuple(lane_ids))
    i0 = int(round(start_s_m / DS_M))
    return Path(xy=path.xy[i0:], yaw_rad=path.yaw_rad[i0:], cmd=path.cmd[i0:], conn=path.conn[i0:],
                lanes=path.lanes)


def route_from(sm: SynthMap, lane_id: str, rng: np.random.Generator | None, movement: str | None = None
               ) -> list[str]:
    """Lane sequence from ``lane_id`` to a map edge, choosing a connector by ``movement`` or at random."""
    route = [lane_id]
    while sm.lanes[route[-1]].successors:
        succ = sm.lanes[route[-1]].successors
        if movement is not None:
            match = [s for s in succ if sm.lanes[s].movement == movement]
            nxt = match[0] if match else succ[0]
        else:
            nxt = succ[int(rng.integers(len(succ)))] if rng is not None else succ[0]
        route.append(nxt)
        if len(route) > 8:
            break
    return route


@dataclass
class Entity:
    track_id: str
    category: str
    kind: Kind
    length_m: float
    width_m: float
    height_m: float
    path: Path | None = None
    xy: np.ndarray = field(default_factory=lambda: np.zeros(2))  # static objects
    yaw_rad: float = 0.0
    s_m: float = 0.0
    v_mps: float = 0.0
    v_des_mps: float = 10.0
    ref_to_center_m: float = 0.0  # the ego's path is of its rear axle
    headway_s: float = 1.3
    min_gap_m: float = 2.0
    a_max_mps2: float = 1.5
    b_comf_mps2: float = 2.0
    # pedestrians
    ped_state: PedState = PedState.WALKING
    crosswalk: int = -1
    cross_len_m: float = 0.0  # the part of the path that is on the road
    patience_s: float = 0.0
    trigger_ego_m: float = 0.0  # scenario pedestrians start only once the ego is this close (along its path)


class Traffic:
    """The simulated world: entities in the local map frame, stepped at ``dt_s``."""

    def __init__(self, sm: SynthMap, entities: list[Entity], dt_s: float, ego_index: int = 0):
        self.sm = sm
        self.ents = entities
        self.dt_s = dt_s
        self.ego = ego_index
        n = len(entities)
        self.active = np.ones(n, bool)
        self.kind = np.array([e.kind for e in entities], np.int64)
        self.length = np.array([e.length_m for e in entities])
        self.width = np.array([e.width_m for e in entities])
        self.height = np.array([e.height_m for e in entities])
        self.ref_off = np.array([e.ref_to_center_m for e in entities])
        self.movers = np.flatnonzero(self.kind == Kind.VEHICLE)
        self.peds = np.flatnonzero(self.kind == Kind.PEDESTRIAN)
        self.time_s = 0.0
        # junction reservation state per entity: 0 approaching / no junction, 1 holder, 2 done
        self.res_state = np.zeros(n, np.int64)
        self.conn = np.full(n, -1, np.int64)
        self.s_in = np.full(n, np.inf)
        self.s_out = np.full(n, np.inf)
        self.stop_s = np.full(n, np.inf)  # extra stop station (e.g. scenario), centre frame
        self.yielding = np.zeros(0, np.int64)  # movers stopped for the scenario pedestrians
        self._pack_paths()
        for i in range(n):
            self._update_junction_info(i)
        self.pos = np.zeros((n, 2))
        self.yaw = np.zeros(n)
        self.vel = np.zeros((n, 2))
        self.observe()
        self.window_xy = np.zeros((len(self.movers), WINDOW // WINDOW_STRIDE, 2))
        self.lead_gap = np.full(len(self.movers), np.inf)
        self.lead_v = np.zeros(len(self.movers))
        self.lead_index = np.full(len(self.movers), -1)

    # --------------------------------------------------------------------------------------------- paths

    def _pack_paths(self) -> None:
        lens = [len(e.path.xy) if e.path is not None else 1 for e in self.ents]
        self.p_max = max(lens) + 4 * WINDOW
        n = len(self.ents)
        self.pxy = np.zeros((n, self.p_max, 2))
        self.pyaw = np.zeros((n, self.p_max))
        self.pvlim = np.zeros((n, self.p_max))
        self.plen = np.ones(n, np.int64)
        for i in range(n):
            self._write_path(i)

    def _write_path(self, i: int) -> None:
        e = self.ents[i]
        if e.path is None:
            self.pxy[i] = e.xy
            self.pyaw[i] = e.yaw_rad
            self.plen[i] = 1
            return
        p = len(e.path.xy)
        if p > self.p_max:  # a longer replacement path: grow the packed arrays
            grow = p - self.p_max + WINDOW
            self.pxy = np.concatenate([self.pxy, np.repeat(self.pxy[:, -1:], grow, 1)], 1)
            self.pyaw = np.concatenate([self.pyaw, np.repeat(self.pyaw[:, -1:], grow, 1)], 1)
            self.pvlim = np.concatenate([self.pvlim, np.repeat(self.pvlim[:, -1:], grow, 1)], 1)
            self.p_max += grow
        self.pxy[i, :p] = e.path.xy
        self.pxy[i, p:] = e.path.xy[-1]
        self.pyaw[i, :p] = e.path.yaw_rad
        self.pyaw[i, p:] = e.path.yaw_rad[-1]
        self.pvlim[i, :p] = e.path.speed_profile(e.v_des_mps)
        self.pvlim[i, p:] = 0.0
        self.plen[i] = p

    def _update_junction_info(self, i: int) -> None:
        e = self.ents[i]
        if e.path is None or e.kind != Kind.VEHICLE:
            return
        idx = np.flatnonzero(e.path.conn >= 0)
        if len(idx) == 0:
            self.conn[i], self.s_in[i], self.s_out[i] = -1, np.inf, np.inf
            self.res_state[i] = 0
            return
        self.conn[i] = int(e.path.conn[idx[0]])
        self.s_in[i] = idx[0] * DS_M
        self.s_out[i] = idx[-1] * DS_M

    def replace_path(self, i: int, path: Path, s_m: float = 0.0) -> None:
        """Give entity ``i`` a new path (e.g. a lane change) starting at station ``s_m``."""
        e = self.ents[i]
        e.path = path
        e.s_m = s_m
        self._write_path(i)
        held = self.res_state[i] == 1
        self._update_junction_info(i)
        if held and self.conn[i] < 0:
            self.res_state[i] = 2

    # --------------------------------------------------------------------------------------------- state

    def station_index(self, i: np.ndarray, s_m: np.ndarray) -> np.ndarray:
        return np.clip(np.round(s_m / DS_M).astype(np.int64), 0, self.plen[i] - 1)

    def interp_pose(self, i: np.ndarray, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (k, 2) and yaws (k,) of entities ``i`` at stations ``s_m`` (linear between samples)."""
        f = np.clip(s_m / DS_M, 0.0, self.plen[i] - 1.0)
        i0 = np.minimum(np.floor(f).astype(np.int64), np.maximum(self.plen[i] - 2, 0))
        i1 = np.minimum(i0 + 1, self.plen[i] - 1)
        t = np.clip(f - i0, 0.0, 1.0)[:, None]
        xy = self.pxy[i, i0] * (1 - t) + self.pxy[i, i1] * t
        dyaw = np.angle(np.exp(1j * (self.pyaw[i, i1] - self.pyaw[i, i0])))
        return xy, self.pyaw[i, i0] + t[:, 0] * dyaw

    def observe(self) -> None:
        """Refresh box-centre positions, yaws and map-frame velocities of every entity."""
        n = len(self.ents)
        idx = np.arange(n)
        s = np.array([e.s_m for e in self.ents])
        v = np.array([e.v_mps for e in self.ents])
        xy, yaw = self.interp_pose(idx, s)
        self.ref_xy = xy
        self.pos = xy + self.ref_off[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
        self.yaw = yaw
        self.vel = v[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
        self.s = s
        self.v = v

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """Active entity indices (ego excluded) and their (k, 9) AgentCol rows (local frame)."""
        idx = np.flatnonzero(self.active)
        idx = idx[idx != self.ego]
        st = np.zeros((len(idx), 9))
        st[:, 0:2] = self.pos[idx]
        st[:, 2] = self.height[idx] / 2
        st[:, 3] = self.yaw[idx]
        st[:, 4] = self.length[idx]
        st[:, 5] = self.width[idx]
        st[:, 6] = self.height[idx]
        st[:, 7:9] = self.vel[idx]
        return idx, st

    # --------------------------------------------------------------------------------------------- leads

    def leads(self) -> tuple[np.ndarray, np.ndarray]:
        """Nearest lead gap (m, front bumper to the object's near extent) and its speed along the path, per mover.

        Vectorised over candidate (mover, object) pairs x window stations; candidates are objects within the
        look-ahead distance and not far behind the mover.
        """
        m = self.movers
        n_e = len(self.ents)
        sc = self.s[m] + self.ref_off[m]
        base = np.floor(sc / DS_M).astype(np.int64)
        widx = np.minimum(base[:, None] + np.arange(0, WINDOW, WINDOW_STRIDE)[None], self.plen[m][:, None] - 1)
        wxy = self.pxy[m[:, None], widx]  # (M, K, 2)
        self.window_xy = wxy
        head = np.stack([np.cos(self.yaw[m]), np.sin(self.yaw[m])], 1)
        rel = self.pos[None, :, :] - self.pos[m][:, None, :]  # (M, E, 2)
        dist2 = np.sum(rel**2, axis=-1)
        fwd = np.sum(rel * head[:, None, :], axis=-1)
        cand = (dist2 < (LOOKAHEAD_M + 10.0) ** 2) & (fwd > -10.0) & self.active[None] & self.active[m][:, None]
        cand &= m[:, None] != np.arange(n_e)[None]
        pm, pe = np.nonzero(cand)
        lead_gap = np.full(len(m), np.inf)
        lead_v = np.zeros(len(m))
        lead_index = np.full(len(m), -1)
        if len(pm):
            d2 = np.sum((wxy[pm] - self.pos[pe][:, None, :]) ** 2, axis=-1)  # (P, K)
            j = np.argmin(d2, axis=1)
            dmin = np.sqrt(d2[np.arange(len(pm)), j])
            wyaw = self.pyaw[m[pm], widx[pm, j]]
            dpsi = self.yaw[pe] - wyaw
            c, s_ = np.abs(np.cos(dpsi)), np.abs(np.sin(dpsi))
            half_lat = 0.5 * (s_ * self.length[pe] + c * self.width[pe])
            half_along = 0.5 * (c * self.length[pe] + s_ * self.width[pe])
            crossing = np.zeros(n_e)
            for p in self.peds:
                e = self.ents[p]
                if e.ped_state == PedState.WALKING and e.crosswalk >= 0 and e.s_m < e.cross_len_m + 0.5:
                    crossing[p] = PED_ROAD_MARGIN_M
            thr = 0.5 * self.width[m[pm]] + half_lat + LEAD_MARGIN_M + crossing[pe]
            ok = (j >= 1) & (dmin < thr)
            gap = np.where(ok, j * (DS_M * WINDOW_STRIDE) - 0.5 * self.length[m[pm]] - half_along, np.inf)
            v_along = np.maximum(0.0, np.hypot(self.vel[pe, 0], self.vel[pe, 1]) * np.cos(dpsi))
            # per mover: the pair with the smallest gap (sort by gap, keep the first row of each mover)
            order = np.lexsort((gap, pm))
            first = order[np.concatenate([[True], pm[order][1:] != pm[order][:-1]])]
            lead_gap[pm[first]] = gap[first]
            hit = np.isfinite(gap[first])
            lead_v[pm[first][hit]] = v_along[first][hit]
            lead_index[pm[first][hit]] = pe[first][hit]
        self.lead_gap, self.lead_v, self.lead_index = lead_gap, lead_v, lead_index
        return lead_gap, lead_v

    # --------------------------------------------------------------------------------------------- junction

    def _junction_stops(self) -> np.ndarray:
        """Stop gap (m) per mover imposed by junction reservations (inf when free to go)."""
        m = self.movers
        out = np.full(len(m), np.inf)
        sc = self.s[m] + self.ref_off[m]
        front = sc + 0.5 * self.length[m]
        rear = sc - 0.5 * self.length[m]
        has = (self.conn[m] >= 0) & self.active[m]
        # release holders whose rear has left the connector
        rel = has & (self.res_state[m] == 1) & (rear > self.s_out[m])
        self.res_state[m[rel]] = 2
        line = self.s_in[m] - STOP_LINE_BACK_M
        waiting = has & (self.res_state[m] == 0)
        # a vehicle already past the line (spawned there or overshooting) simply holds the junction
        self.res_state[m[waiting & (front > line + 1.0)]] = 1
        waiting &= self.res_state[m] == 0
        gap_line = line - front
        v = self.v[m]
        # only the front vehicle of a queue (or one following a holder of the same connector) may request:
        # granting queued vehicles behind a waiting one could deadlock the junction
        li = self.lead_index
        lead_ok = self.lead_gap >= gap_line - 0.5
        same = (li >= 0) & (self.res_state[np.maximum(li, 0)] == 1) & (self.conn[np.maximum(li, 0)] == self.conn[m])
        req = waiting & (gap_line < 5.0 + v**2 / (2 * 2.5) + 1.0 * v) & (lead_ok | same)
        holders = set(self.conn[m[(self.res_state[m] == 1) & self.active[m]]].tolist())
        conns = self.sm.connectors
        order = np.flatnonzero(req)
        eta = gap_line[order] / np.maximum(v[order], 1.0)
        for q in order[np.argsort(eta, kind="stable")]:
            c = int(self.conn[m[q]])
            blocked = any(conns[h] in self.sm.conflicts[conns[c]] for h in holders)
            if blocked:
                out[q] = gap_line[q]
            else:
                self.res_state[m[q]] = 1
                holders.add(c)
        return out

    # --------------------------------------------------------------------------------------------- pedestrians

    def _crosswalk_clear(self, cw_index: int, t_gap_s: float, b_stop_mps2: float) -> tuple[bool, float]:
        """Whether every vehicle whose path enters crosswalk ``cw_index`` ahead could stop before it; also the
        ego's along-path distance to it (inf if its path does not cross)."""
        key = (cw_index, t_gap_s, b_stop_mps2)
        if key in self._cw_cache:
            return self._cw_cache[key]
        cw = self.sm.crosswalks[cw_index]
        along = np.array([-cw.across[1], cw.across[0]])
        rel = self.window_xy - cw.center
        inside = (np.abs(rel @ cw.across) <= cw.half_across_m + 1.0) & (np.abs(rel @ along) <= cw.half_width_m + 1.5)
        hit = inside.any(axis=1)
        first = np.argmax(inside, axis=1) * (DS_M * WINDOW_STRIDE) - 0.5 * self.length[self.movers]
        v = self.v[self.movers]
        # stopped vehicles outside the crossing do not block it
        need = np.where(v < 0.3, 0.5, np.maximum(v * t_gap_s, v**2 / (2 * b_stop_mps2) + 6.0))
        act = self.active[self.movers]
        clear = not np.any(hit & act & (first < need))
        ego_k = np.flatnonzero(self.movers == self.ego)
        ego_d = float(first[ego_k[0]]) if len(ego_k) and hit[ego_k[0]] else np.inf
        self._cw_cache[key] = (clear, ego_d)
        self._cw_hits = (hit & act, first)
        return clear, ego_d

    def _ped_past_ego(self, p: int) -> bool:
        """A crossing pedestrian is done, or walking and already more than 4 m beyond the ego's path."""
        e = self.ents[p]
        if e.ped_state == PedState.DONE:
            return True
        if e.ped_state == PedState.WAITING:
            return False
        k = self.ego
        n = np.array([-np.sin(self.yaw[k]), np.cos(self.yaw[k])])
        d = float((self.pos[p] - self.pos[k]) @ n)
        heading = float(np.array([np.cos(self.yaw[p]), np.sin(self.yaw[p])]) @ n)
        return abs(d) > 4.0 and np.sign(d) == np.sign(heading)

    def _cw_crosswalk_clear_fresh(self, cw_index: int) -> None:
        """Recompute the per-mover crossing hits of ``cw_index`` (bypassing the per-step cache)."""
        self._cw_cache.pop((cw_index, 0.0, 4.0), None)
        self._crosswalk_clear(cw_index, 0.0, 4.0)

    def _step_pedestrians(self) -> None:
        self._cw_cache: dict[tuple[int, float, float], tuple[bool, float]] = {}
        trig = [p for p in self.peds if self.ents[p].trigger_ego_m > 0]
        if len(self.yielding) and all(self._ped_past_ego(p) for p in trig):
            self.stop_s[self.yielding] = np.inf  # the pedestrians are past the ego's path: go on
            self.yielding = np.zeros(0, np.int64)
        for p in self.peds:
            e = self.ents[p]
            if not self.active[p]:
                continue
            if e.ped_state == PedState.WAITING:
                if self.time_s < e.patience_s:
                    continue
                if e.trigger_ego_m > 0:
                    clear, ego_d = self._crosswalk_clear(e.crosswalk, 0.0, 4.0)
                    ego = self.ents[self.ego]
                    if ego_d < e.trigger_ego_m and ego_d > ego.v_mps**2 / (2 * 3.5) and not np.isfinite(
                            self.stop_s[self.ego]):
                        # the ego and every vehicle that can still stop comfortably yield: stop 2 m before it
                        self._cw_crosswalk_clear_fresh(e.crosswalk)
                        hit, first = self._cw_hits
                        m = self.movers
                        can = hit & (first > self.v[m] ** 2 / (2 * 3.5))
                        sc = self.s[m] + self.ref_off[m]
                        self.stop_s[m[can]] = np.minimum(self.stop_s[m[can]],
                                                         (sc + first + 0.5 * self.length[m] - 2.0)[can])
                        self.yielding = m[can]
                    go = clear and ego_d < e.trigger_ego_m
                else:
                    go, _ = self._crosswalk_clear(e.crosswalk, 5.0, 2.0)
                if go:
                    e.ped_state = PedState.WALKING
                    e.v_mps = e.v_des_mps
                continue
            if e.ped_state == PedState.WALKING:
                e.s_m += e.v_mps * self.dt_s
                if e.s_m >= e.path.length_m:
                    e.s_m = e.path.length_m
                    e.v_mps = 0.0
                    e.ped_state = PedState.DONE

    # --------------------------------------------------------------------------------------------- step

    def step(self) -> None:
        """Advance every entity by ``dt_s`` (call :meth:`observe` afterwards; done here)."""
        m = self.movers
        lead_gap, lead_v = self.leads()
        j_gap = self._junction_stops()
        sc = self.s[m] + self.ref_off[m]
        front = sc + 0.5 * self.length[m]
        end_gap = (self.plen[m] - 1) * DS_M + self.ref_off[m] - front + 1.0
        extra_gap = self.stop_s[m] - front
        stop_gap = np.minimum(np.minimum(j_gap, extra_gap), np.where(m == self.ego, end_gap - 4.0, np.inf))
        use_stop = stop_gap < lead_gap
        gap = np.where(use_stop, stop_gap, lead_gap)
        vl = np.where(use_stop, 0.0, lead_v)
        v = self.v[m]
        p = [self.ents[i] for i in m]
        a_max = np.array([e.a_max_mps2 for e in p])
        b = np.array([e.b_comf_mps2 for e in p])
        t_h = np.array([e.headway_s for e in p])
        s0 = np.array([e.min_gap_m for e in p])
        v0 = np.maximum(self.pvlim[m, self.station_index(m, self.s[m])], 0.5)
        s_star = s0 + np.maximum(0.0, v * t_h + v * (v - vl) / (2 * np.sqrt(a_max * b)))
        inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.05)) ** 2, 0.0)
        acc = a_max * (1 - (v / v0) ** 4 - inter)
        acc = np.clip(acc, A_MIN_MPS2, a_max)
        v_new = np.maximum(0.0, v + acc * self.dt_s)
        ds = 0.5 * (v + v_new) * self.dt_s
        # never drive into the lead or the stop beyond what is left of the gap
        ds = np.minimum(ds, np.maximum(gap - 0.3, 0.0))
        for k, i in enumerate(m):
            e = self.ents[i]
            if not self.active[i]:
                continue
            e.s_m += float(ds[k])
            e.v_mps = float(v_new[k]) if ds[k] > 0 or v_new[k] == 0 else 0.0
            if i != self.ego and e.s_m + e.ref_to_center_m + 0.5 * e.length_m >= (self.plen[i] - 1) * DS_M:
                self.active[i] = False  # left the map
        self._step_pedestrians()
        self.time_s += self.dt_s
        self.observe()
