"""The expert ego: follows a lane route with IDM (yielding at junctions and to pedestrians, stopping behind leads),
changes lanes when its plan or a slow lead asks for it and the target-lane gaps are safe, and derives its driving
command from the route (LEFT/RIGHT when a turn or lane change lies within ``command_lookahead_m``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.sources.synth.maps import SynthMap, resample_polyline
from pipeline.sources.synth.traffic import DS_M, Kind, Path, Traffic, lane_path, path_from_xy, route_from
from pipeline.types import DrivingCommand


@dataclass
class ExpertPlan:
    """What the ego intends: its current road lane, an optional planned lane change and the junction movement."""

    lane_id: str
    movement: str | None = None
    planned_change: str = ""  # "left" | "right" | "" : change lanes once, as soon as safe after ``change_after_s``
    change_after_s: float = 0.0
    required_lane: str = ""  # a lane the ego must reach before the junction (turn lanes)
    allow_overtake: bool = True
    command_lookahead_m: float = 25.0


class Expert:
    """Drives entity ``traffic.ego`` (whose path is of its rear axle)."""

    def __init__(self, traffic: Traffic, plan: ExpertPlan):
        self.tr = traffic
        self.sm: SynthMap = traffic.sm
        self.plan = plan
        self.change_end_s = -1.0  # path station where an ongoing lane change ends
        self.pending_lane = ""
        self.done_planned = False
        self.lane_changes = 0

    @property
    def ego(self):  # noqa: ANN201 - Entity
        return self.tr.ents[self.tr.ego]

    def command(self) -> int:
        """The driving command at the current step from the route ahead."""
        e = self.ego
        i0 = int(np.clip(round(e.s_m / DS_M), 0, len(e.path.cmd) - 1))
        ahead = e.path.cmd[i0:i0 + int(self.plan.command_lookahead_m / DS_M) + 1]
        turn = ahead[ahead != DrivingCommand.STRAIGHT]
        return int(turn[0]) if len(turn) else int(DrivingCommand.STRAIGHT)

    def _dist_to_junction(self) -> float:
        k = self.tr.ego
        return float(self.tr.s_in[k] - self.ego.s_m) if np.isfinite(self.tr.s_in[k]) else np.inf

    def update(self) -> None:
        """Decide on lane changes before the traffic step."""
        e = self.ego
        if self.change_end_s >= 0:
            if e.s_m >= self.change_end_s:
                self.change_end_s = -1.0
                self.plan.lane_id = self.pending_lane
                self.lane_changes += 1
            return
        if self.sm.lanes[self.plan.lane_id].is_intersection or e.path.conn[min(int(e.s_m / DS_M),
                                                                                len(e.path.conn) - 1)] >= 0:
            return
        d_junction = self._dist_to_junction()
        lp = self.sm.lanes[self.plan.lane_id]
        want = ""
        if self.plan.required_lane and self.plan.required_lane != self.plan.lane_id:
            if d_junction < 45.0:  # too late: keep the lane and take whatever it allows
                self.plan.required_lane = ""
            else:
                want = "left" if self._side_of(self.plan.required_lane) > 0 else "right"
        elif self.plan.planned_change and not self.done_planned and self.tr.time_s >= self.plan.change_after_s:
            want = self.plan.planned_change
        elif self.plan.allow_overtake and d_junction > 60.0:
            want = self._overtake_side(lp)
        if not want or d_junction < 45.0 and not self.plan.required_lane:
            return
        target = lp.left_neighbor if want == "left" else lp.right_neighbor
        if not target:
            self.done_planned = self.done_planned or bool(self.plan.planned_change)
            return
        if self._gaps_ok(target):
            self._start_change(target, want)
            if self.plan.planned_change:
                self.done_planned = True

    def _side_of(self, lane_id: str) -> float:
        """> 0 when ``lane_id`` is to the left of the ego."""
        c = self.sm.lanes[lane_id].center
        j = int(np.argmin(np.linalg.norm(c - self.tr.ref_xy[self.tr.ego], axis=1)))
        d = c[j] - self.tr.ref_xy[self.tr.ego]
        return float(-np.sin(self.tr.yaw[self.tr.ego]) * d[0] + np.cos(self.tr.yaw[self.tr.ego]) * d[1])

    def _overtake_side(self, lp) -> str:  # noqa: ANN001
        k = int(np.flatnonzero(self.tr.movers == self.tr.ego)[0])
        li = int(self.tr.lead_index[k])
        if li < 0 or self.tr.kind[li] == Kind.PEDESTRIAN or self.tr.lead_gap[k] > 40.0:
            return ""
        if self.tr.lead_v[k] > 0.6 * self.ego.v_des_mps:
            return ""
        return "left" if lp.left_neighbor else ("right" if lp.right_neighbor else "")

    def _gaps_ok(self, target: str) -> bool:
        """Safe gaps to everything in the target lane (ahead: time gap 1.2 s; behind: follower's 1.5 s + closing)."""
        tr, k = self.tr, self.tr.ego
        centre, _ = resample_polyline(self.sm.lanes[target].center, 1.0)
        s_c = np.arange(len(centre)) * 1.0
        pts = np.concatenate([tr.pos, tr.pos[k:k + 1]])
        d = np.linalg.norm(pts[:, None, :] - centre[None], axis=-1)
        j = np.argmin(d, axis=1)
        lat = d[np.arange(len(pts)), j]
        s_o, s_e = s_c[j[:-1]], s_c[j[-1]]
        v_e = self.ego.v_mps
        for o in np.flatnonzero(tr.active & (lat[:-1] < 0.5 * self.sm.lane_w_m + 0.5 * tr.width - 0.2)):
            if o == k:
                continue
            dist = s_o[o] - s_e
            clear = abs(dist) - 0.5 * (tr.length[o] + tr.length[k])
            v_o = float(np.linalg.norm(tr.vel[o]))
            if dist >= 0:
                need = max(8.0, 1.2 * v_e + 2.0 * max(0.0, v_e - v_o))
            else:
                need = max(8.0, 1.5 * v_o + 2.5 * max(0.0, v_o - v_e))
            if clear < need:
                return False
        return True

    def _start_change(self, target: str, side: str) -> None:
        tr, e = self.tr, self.ego
        cur = e.path
        i0 = int(round(e.s_m / DS_M))
        centre = self.sm.lanes[target].center
        dense, _ = resample_polyline(centre, DS_M)
        j = int(np.argmin(np.linalg.norm(dense - cur.xy[min(i0, len(cur.xy) - 1)], axis=1)))
        movement = self.plan.movement
        route = route_from(self.sm, target, None, movement=movement)
        new_b = lane_path(self.sm, route, start_s_m=j * DS_M)
        length_m = float(np.clip(3.0 * max(e.v_mps, 4.0), 20.0, 45.0))
        n = int(length_m / DS_M)
        n = min(n, len(cur.xy) - i0 - 1, len(new_b.xy) - 1)
        u = np.linspace(0.0, 1.0, n)
        alpha = (u * u * (3 - 2 * u))[:, None]  # smoothstep: zero lateral speed at both ends
        blend = (1 - alpha) * cur.xy[i0:i0 + n] + alpha * new_b.xy[:n]
        xy = np.concatenate([blend, new_b.xy[n:]])
        cmd_side = DrivingCommand.LEFT if side == "left" else DrivingCommand.RIGHT
        cmd = np.concatenate([np.full(n, int(cmd_side)), new_b.cmd[n:]])
        conn = np.concatenate([np.full(n, -1), new_b.conn[n:]])
        path = path_from_xy(xy, cmd, conn, new_b.lanes)
        tr.replace_path(tr.ego, path, 0.0)
        self.change_end_s = (n - 1) * DS_M
        self.pending_lane = target
        if self.plan.required_lane == target:
            self.plan.required_lane = ""


def initial_path(sm: SynthMap, plan: ExpertPlan, start_s_m: float) -> Path:
    route = route_from(sm, plan.lane_id, None, movement=plan.movement)
    return lane_path(sm, route, start_s_m=start_s_m)
