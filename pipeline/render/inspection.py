"""Pictures and exports of mined negatives: the BEV + factor-table picture of a scene, its HTML page, the per-scene
MCAP for Foxglove, the summary table and charts (``dawam-pipeline inspect`` is :mod:`pipeline.stages.inspect`)."""

from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.formats.negatives import NegativeTable
from pipeline.mining import FAILURE_NAMES
from pipeline.pdm.labels import PASS_FAIL_COLUMNS
from pipeline.render.bev import (
    EXPERT_BGR,
    FAILURE_BGR,
    HIGHLIGHT_BGR,
    Trajectory,
    box_corners_xy,
    draw_legend,
    ego_box_xy,
    fit_view,
    render_bev,
    scene_legend,
)
from pipeline.types import STATIC_TYPES, CameraInfo, Scene, SceneAgentCol

TABLE_COLUMNS = ("NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS")  # the picture's factor table, NAVSIM order + DDC
_FONT = cv2.FONT_HERSHEY_SIMPLEX


# ---------------------------------------------------------------------------------------------- what the labels saw

_SIM_DT_S = 0.1
_TTC_OFFSETS = (0, 3, 6, 9)  # NAVSIM's TTC projections (steps of 0.1 s), as pipeline.pdm.collision.TTC_OFFSETS
_TTC_STOPPED_MPS = 5e-3  # below this the ego is not projected (pipeline.pdm.collision.TTC_STOPPED_SPEED_MPS)
_FAILURE_STEP_KIND = ("collision", "ttc", "offroad")  # kinds whose first_failure_s is a labeler step


def simulated_states(scene: Scene, poses: np.ndarray) -> np.ndarray:
    """The ego states the labeler scored for candidates ``poses`` (H, T, 3) at 0.5 s: resampled to 41 states at
    0.1 s and tracked from the logged t0 state with the LQR tracker + bicycle model, exactly as
    :func:`pipeline.pdm.score.score` does (its public functions, not a copy). Returns (H, 41, 11) states
    (:class:`pipeline.pdm.simulate.StateCol`: rear axle x, y, yaw, then ego-frame velocity, ...)."""
    from pipeline.pdm.context import SIM_TIMES_S
    from pipeline.pdm.simulate import initial_state, resample_poses, simulate
    from pipeline.types import FUTURE_DT_S

    cand = np.asarray(poses, np.float64)
    if cand.ndim == 2:
        cand = cand[None]
    if len(cand) == 0:
        return np.zeros((0, len(SIM_TIMES_S), 11))
    full = np.concatenate([np.zeros((len(cand), 1, 3)), cand], axis=1)
    times = np.concatenate([[0.0], FUTURE_DT_S * np.arange(1, cand.shape[1] + 1)])
    ego = np.asarray(scene.world.ego, np.float64)
    if np.any(np.abs(ego[:3]) > 1e-6):
        raise ValueError(f"{scene.scene_id}: world is not in the t0 rear-axle frame (ego pose {ego[:3]}); shard "
                         "scenes are")
    init = initial_state(ego[3:7])
    return simulate(resample_poses(full, times, SIM_TIMES_S), init, scene.ego_spec)


def _corners(cx: np.ndarray, cy: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    return box_corners_xy(np.stack([cx, cy], -1), yaw, length, width)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of convex quads ``a`` (..., 4, 2) and ``b`` (..., 4, 2) (boxes): True where they
    overlap (touching counts)."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    hit = np.ones(a.shape[:-2], bool)
    for poly in (a, b):
        edge = np.roll(poly, -1, axis=-2) - poly
        axes = np.stack([-edge[..., 1], edge[..., 0]], -1)[..., :2, :]  # a rectangle: two axes suffice
        for k in range(2):
            ax = axes[..., k, None, :]
            pa, pb = (np.sum(q * ax, -1) for q in (a, b))
            hit &= (pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1))
    return hit


def infer_ttc_agent(scene: Scene, state: np.ndarray, step: int, only: int | None = None) -> tuple[int, int]:
    """The agent a TTC violation at ``step`` is about, found geometrically (for negatives mined before the labeler
    reported ``ttc_agent``), and the frame of the contact: the simulated ego box at ``step`` projected along its
    heading by speed × 0, 0.3, 0.6, 0.9 s (NAVSIM's TTC rule) is tested against the agents at frame
    ``step + offset``; the first offset with an overlap gives the agent (the nearest of several). Without any
    overlap, the agent nearest the ego box at ``step``. ``only``: test that agent slot only (the labeler's agent:
    this finds its frame). Returns (agent slot, the 0.1 s frame of the overlap); (-1, step) when there is none."""
    w, ego = scene.world, scene.ego_spec
    st, va = np.asarray(w.agent_states, np.float64), np.asarray(w.agent_valid, bool)
    if st.shape[1] == 0:
        return -1, step
    pad = (np.asarray(w.agent_tokens).astype(str) == "") | (np.asarray(w.agent_types).astype(str) == "")
    s = np.asarray(state, np.float64)[step]
    yaw, speed = s[2], float(np.hypot(s[3], s[4]))
    d = np.array([np.cos(yaw), np.sin(yaw)])
    centre = s[:2] + ego.rear_axle_to_center_m * d
    offsets = _TTC_OFFSETS if speed >= _TTC_STOPPED_MPS else (0,)
    for off in offsets:
        f = step + off
        if f >= st.shape[0]:
            break
        c = centre + speed * off * _SIM_DT_S * d
        ego_box = _corners(c[0:1], c[1:2], np.array([yaw]), np.array([ego.length_m]), np.array([ego.width_m]))
        ok = va[f] & ~pad
        if only is not None:
            ok &= np.arange(len(ok)) == only
        a = st[f]
        boxes = _corners(a[:, SceneAgentCol.CX], a[:, SceneAgentCol.CY], a[:, SceneAgentCol.YAW],
                         a[:, SceneAgentCol.LENGTH], a[:, SceneAgentCol.WIDTH])
        hit = ok & boxes_overlap(ego_box, boxes)
        if hit.any():
            dist = np.hypot(a[:, SceneAgentCol.CX] - c[0], a[:, SceneAgentCol.CY] - c[1])
            return int(np.flatnonzero(hit)[np.argmin(dist[hit])]), f
    f = min(step, st.shape[0] - 1)
    if only is not None:
        return only, step
    ok = va[f] & ~pad
    if not ok.any():
        return -1, step
    dist = np.hypot(st[f, :, SceneAgentCol.CX] - centre[0], st[f, :, SceneAgentCol.CY] - centre[1])
    dist[~ok] = np.inf
    return int(np.argmin(dist)), f


@dataclass(frozen=True)
class Failures:
    """What the labels measured for a scene's negatives: the simulated ego, the failure step and the agent.

    Attributes:
        states: (H, 41, 11) simulated states (:func:`simulated_states`).
        expert_states: (41, 11) the expert's simulated states.
        step: (H,) int, the 0.1 s step of the first failure (-1: no step, e.g. pdms_drop).
        agent: (H,) int, agent slot involved (-1 none): the labeler's collision / TTC agent (inferred only for TTC
            negatives mined before the labeler reported one).
        agent_frame: (H,) int, the 0.1 s frame at which that agent is involved (the step; for TTC the frame of the
            projected-box overlap, step + 0..9).
        inferred: (H,) bool, the agent was found geometrically (:func:`infer_ttc_agent`), not by the labeler.
        agent_id: (H,) full track ids ("" none).
    """

    states: np.ndarray
    expert_states: np.ndarray
    step: np.ndarray
    agent: np.ndarray
    agent_frame: np.ndarray
    inferred: np.ndarray
    agent_id: tuple[str, ...]


def analyse_failures(scene: Scene, rec: dict[str, np.ndarray]) -> Failures:
    """Simulate every negative (and the expert) as the labeler did and name the agent of each failure."""
    poses = np.asarray(rec["poses"], np.float64)
    states = simulated_states(scene, np.concatenate([poses, np.asarray(scene.expert_future, np.float64)[None]]))
    h = len(poses)
    tokens = np.asarray(scene.world.agent_tokens).astype(str)
    step = np.full(h, -1, np.int64)
    agent = np.asarray(rec["agent_index"], np.int64).copy()
    inferred = np.zeros(h, bool)
    frame = np.full(h, -1, np.int64)
    for i in range(h):
        t = float(rec["first_failure_s"][i])
        kind = str(rec["failure"][i])
        if np.isfinite(t) and kind in _FAILURE_STEP_KIND:
            step[i] = int(np.clip(round(t / _SIM_DT_S), 0, states.shape[1] - 1))
        if kind == "ttc" and step[i] >= 0 and agent[i] >= 0:  # the labeler's agent; find its contact frame
            frame[i] = infer_ttc_agent(scene, states[i], int(step[i]), only=int(agent[i]))[1]
        elif (kind == "ttc" or kind == "collision") and agent[i] < 0 and step[i] >= 0:
            agent[i], frame[i] = infer_ttc_agent(scene, states[i], int(step[i]))
            inferred[i] = agent[i] >= 0
        if frame[i] < 0:
            frame[i] = step[i]
    ids = tuple(str(rec["agent_id"][i]) if not inferred[i] and str(rec["agent_id"][i])
                else (str(tokens[agent[i]]) if agent[i] >= 0 else "") for i in range(h))
    return Failures(states=states[:h], expert_states=states[h], step=step, agent=agent, agent_frame=frame,
                    inferred=inferred, agent_id=ids)


# ---------------------------------------------------------------------------------------------- one picture


def _trajectories(scene: Scene, rec: dict[str, np.ndarray], fail: Failures | None = None) -> list[Trajectory]:
    """Simulated paths (thin), then the candidates farthest first (the closest on top), then the expert on top."""
    out = []
    if fail is not None:
        for i in range(len(rec["dist_m"]))[::-1]:
            kind = str(rec["failure"][i])
            out.append(Trajectory(fail.states[i, 1:, :3], FAILURE_BGR.get(kind, (200, 200, 200)),
                                  "simulated (LQR-tracked) paths", thickness=1, dots=False, dt_s=_SIM_DT_S))
        out.append(Trajectory(fail.expert_states[1:, :3], EXPERT_BGR, "simulated (LQR-tracked) paths", thickness=1,
                              dots=False, dt_s=_SIM_DT_S))
    for i in range(len(rec["dist_m"]))[::-1]:
        kind = str(rec["failure"][i])
        out.append(Trajectory(rec["poses"][i], FAILURE_BGR.get(kind, (200, 200, 200)), f"{kind} candidate",
                              tag=str(i + 1), ticks=True))
    return out + [Trajectory(scene.expert_future, EXPERT_BGR, "expert (ticks: 1-4 s)", dashed=True, ticks=True,
                             tick_labels=True)]


def _raw_pose(poses: np.ndarray, t: float) -> np.ndarray:
    """Rear-axle pose of a candidate at ``t`` s, interpolated on its 0.5 s poses (t0 = origin)."""
    t_knots = 0.5 * np.arange(0, len(poses) + 1)
    p = np.concatenate([np.zeros((1, 3)), np.asarray(poses, np.float64)], 0)
    yaw = np.unwrap(p[:, 2])
    return np.array([np.interp(t, t_knots, p[:, 0]), np.interp(t, t_knots, p[:, 1]), np.interp(t, t_knots, yaw)])


def _failure_poses(rec: dict[str, np.ndarray], fail: Failures) -> list[tuple[np.ndarray, tuple[int, int, int], str]]:
    """At each negative's first failure: the *simulated* ego pose the labels measured (solid) and the raw
    candidate's pose at the same time (faint, beside it)."""
    out = []
    for i in range(len(rec["dist_m"])):
        t = float(rec["first_failure_s"][i])
        if not np.isfinite(t):
            continue
        colour = FAILURE_BGR.get(str(rec["failure"][i]), (200, 200, 200))
        out.append((_raw_pose(rec["poses"][i], t), colour, "faint"))
        k = int(fail.step[i]) if fail.step[i] >= 0 else int(np.clip(round(t / _SIM_DT_S), 0, fail.states.shape[1] - 1))
        out.append((fail.states[i, k, :3].copy(), colour, "solid"))
    return out


def _fmt(v: float) -> str:
    return "nan" if not np.isfinite(v) else (f"{v:.0f}" if v in (0.0, 1.0) else f"{v:.2f}")


def _agent_keys(fail: Failures | None) -> dict[str, str]:
    """Short keys (a, b, ...) for the involved agents' full ids, in order of first appearance."""
    keys: dict[str, str] = {}
    for a in (fail.agent_id if fail is not None else ()):
        if a and a not in keys:
            n = len(keys)
            keys[a] = chr(ord("a") + n % 26) + ("" if n < 26 else str(n // 26))
    return keys


def table_rows(rec: dict[str, np.ndarray], columns: list[str], fail: Failures | None = None,
               short_agents: bool = False) -> list[dict[str, str]]:
    """Factor table of one scene: the expert, then one row per negative (strings, for the panel and HTML). The agent
    is the full track id (``short_agents``: its key a, b, ... as listed under the picture's table); ``(inferred)``
    / ``*`` marks an agent found geometrically (TTC) rather than reported by the labeler."""
    col = {c: i for i, c in enumerate(columns)}
    keys = _agent_keys(fail)
    rows = [{"#": "E", "kind": "expert", "src": "log", "d[m]": "0.00", "t[s]": "", "agent": "",
             **{c: _fmt(float(rec["expert_labels"][col[c]])) for c in TABLE_COLUMNS}}]
    for i in range(len(rec["dist_m"])):
        src = str(rec["source"][i])
        if src == "perturbation":
            lat, sc, hd = (float(v) for v in rec["perturb_params"][i])
            src = f"pert {lat:+.1f}m x{sc:.2f} {hd:+.2f}r"
        else:
            src = f"bank {int(rec['bank_index'][i])}"
        t = float(rec["first_failure_s"][i])
        agent = fail.agent_id[i] if fail is not None else str(rec["agent_id"][i])
        inferred = bool(fail.inferred[i]) if fail is not None else False
        if short_agents and agent:
            agent = keys.get(agent, agent) + ("*" if inferred else "")
        elif inferred:
            agent += " (inferred)"
        rows.append({"#": str(i + 1), "kind": str(rec["failure"][i]), "src": src, "d[m]": f"{rec['dist_m'][i]:.2f}",
                     "t[s]": "" if not np.isfinite(t) else f"{t:.1f}", "agent": agent,
                     **{c: _fmt(float(rec["labels"][i, col[c]])) for c in TABLE_COLUMNS}})
    return rows


def _panel(rows: list[dict[str, str]], width: int, height: int, cams: list[np.ndarray], title: str,
           notes: list[str] = (), legend: list = ()) -> np.ndarray:
    img = np.full((height, width, 3), (28, 28, 28), np.uint8)
    y = 8
    if cams:
        w_each = (width - 8 * (len(cams) + 1)) // len(cams)
        h_cap = int(0.3 * height)  # portrait cameras must not push the table off the panel
        x = 8
        hmax = 0
        for c in cams:
            h = max(1, int(round(c.shape[0] * w_each / c.shape[1])))
            ww = w_each
            if h > h_cap:
                ww, h = max(1, int(round(w_each * h_cap / h))), h_cap
            img[y:y + h, x:x + ww] = cv2.resize(c, (ww, h), interpolation=cv2.INTER_AREA)[: height - y]
            cv2.putText(img, "t0-0.5 s" if x == 8 and len(cams) > 1 else "t0", (x + 4, y + 16), _FONT, 0.4,
                        (255, 255, 255), 1, cv2.LINE_AA)
            x += w_each + 8
            hmax = max(hmax, h)
        y += hmax + 10
    cv2.putText(img, title, (8, y + 14), _FONT, 0.45, (235, 235, 235), 1, cv2.LINE_AA)
    y += 32
    keys = ["#", "kind", "d[m]", "t[s]", *TABLE_COLUMNS, "src", "agent"]
    widths = {"#": 24, "kind": 74, "d[m]": 42, "t[s]": 34, "src": 168, "agent": 50}
    scale = 0.38
    x = 8
    xs = {}
    for k in keys:
        xs[k] = x
        x += widths.get(k, 38)
    for k in keys:
        cv2.putText(img, k, (xs[k], y), _FONT, scale, (180, 180, 180), 1, cv2.LINE_AA)
    y += 6
    cv2.line(img, (8, y), (width - 8, y), (90, 90, 90), 1)
    legend_h = 8 + 20 * (-(-len(legend) // 2)) if legend else 0
    bottom = height - legend_h - 10 - 16 * len(notes)
    for n_row, r in enumerate(rows):
        y += 18
        if y > bottom:
            cv2.putText(img, f"... {len(rows) - n_row} more rows in the HTML table", (8, y), _FONT, scale,
                        (180, 180, 180), 1, cv2.LINE_AA)
            y += 4
            break
        colour = EXPERT_BGR if r["kind"] == "expert" else FAILURE_BGR.get(r["kind"], (200, 200, 200))
        for k in keys:
            c = colour if k in ("#", "kind") else (225, 225, 225)
            if k in PASS_FAIL_COLUMNS and r[k] not in ("1", "nan"):
                c = (90, 90, 255)  # a failing / partial factor stands out
            cv2.putText(img, r[k], (xs[k], y), _FONT, scale, c, 1, cv2.LINE_AA)
    y += 8
    for line in notes:
        y += 16
        cv2.putText(img, line, (8, y), _FONT, scale, (215, 215, 215), 1, cv2.LINE_AA)
    if legend:
        draw_legend(img, legend, origin_px=(4, height - legend_h - 4), scale=0.4, columns=2,
                    column_w=(width - 8) // 2)
    return img


def render_scene_parts(scene: Scene, rec: dict[str, np.ndarray], columns: list[str], *, size_px: int = 800,
                       range_m: float = 60.0, with_camera: bool = True, fail: Failures | None = None,
                       legend_in_bev: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The BEV (cropped to the content, at most ``range_m`` wide) and the side panel (camera frames, the factor
    table, the involved agents' full ids, the legend) of one scene."""
    fail = fail if fail is not None else analyse_failures(scene, rec)
    trajs = _trajectories(scene, rec, fail)
    # every involved agent, outlined at t0 and at its failure step
    pairs = sorted({(int(a), int(f)) for a, f in zip(fail.agent, fail.agent_frame) if a >= 0})
    view = _content_view(scene, rec, fail, size_px, range_m)
    bev = render_bev(scene, trajs, view=view, highlight_agents=pairs, footprint_at=_failure_poses(rec, fail),
                     title=scene.scene_id, legend=legend_in_bev)
    cams = []
    if with_camera:
        for jpg in scene.obs.camera_jpegs:
            im = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR) if jpg else None
            if im is not None:
                cams.append(im)
    n = len(rec["dist_m"])
    title = (f"{n} negative{'s' if n != 1 else ''}; labelled {int(rec['bank_candidates'])} bank + "
             f"{int(rec['perturb_candidates'])} perturbed")
    keys = _agent_keys(fail)
    types = np.asarray(scene.world.agent_types).astype(str)
    tokens = np.asarray(scene.world.agent_tokens).astype(str)
    notes = []
    for aid, key in keys.items():
        slot = np.flatnonzero(tokens == aid)
        typ = types[slot[0]] if len(slot) else "?"
        inf = [str(i + 1) for i in range(n) if fail.agent_id[i] == aid and fail.inferred[i]]
        notes.append(f"{key} = {aid} ({typ})" + (f"; * rows {','.join(inf)}: inferred (TTC box overlap)"
                                                  if inf else ""))
    legend = scene_legend(scene, trajs, highlight=bool(pairs), footprints=[
        ((235, 235, 235), "simulated ego at 1st failure (kind colour)", "outline"),
        ((235, 235, 235), "raw candidate then (faint)", "faint")] if len(_failure_poses(rec, fail)) else [])
    panel = _panel(table_rows(rec, columns, fail, short_agents=True), int(size_px * 0.85), size_px, cams, title,
                   notes[:6], legend)
    return bev, panel


def _content_view(scene: Scene, rec: dict[str, np.ndarray], fail: Failures, size_px: int, range_m: float):
    """A window around what the picture is about: the ego, the expert, every candidate and its simulated path,
    the involved agents at their failure frames (+ 5 m; at least 24 m, at most ``range_m``; narrower than tall, down
    to 0.6, when the content is)."""
    pts = [ego_box_xy(np.zeros(3), scene.ego_spec), np.asarray(scene.expert_future, np.float64)[:, :2],
           fail.expert_states[:, :2]]
    if len(rec["dist_m"]):
        pts += [np.asarray(rec["poses"], np.float64)[..., :2].reshape(-1, 2), fail.states[..., :2].reshape(-1, 2)]
    st, va = np.asarray(scene.world.agent_states, np.float64), np.asarray(scene.world.agent_valid, bool)
    for a, f in zip(fail.agent.tolist(), fail.agent_frame.tolist()):  # at the failure (t0 may be far away)
        if a >= 0 and 0 <= f < st.shape[0] and va[f, a]:
            pts.append(st[f, a, [SceneAgentCol.CX, SceneAgentCol.CY]][None])
    return fit_view(np.concatenate([np.asarray(p).reshape(-1, 2) for p in pts]), size_px, range_m,
                    min_range_m=min(24.0, range_m), margin_m=5.0, keep_xy=pts[0], min_aspect=0.6)


def render_scene(scene: Scene, rec: dict[str, np.ndarray], columns: list[str], *, size_px: int = 800,
                 range_m: float = 60.0, with_camera: bool = True) -> np.ndarray:
    """The full inspect picture of one scene: BEV (left) and a panel with camera frames and the factor table."""
    bev, panel = render_scene_parts(scene, rec, columns, size_px=size_px, range_m=range_m, with_camera=with_camera)
    return np.concatenate([bev, panel], axis=1)


def png_bytes(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def render_thumbnail(scene: Scene, rec: dict[str, np.ndarray], fail: Failures, thumb_px: int = 320,
                     range_m: float = 60.0) -> np.ndarray:
    """The gallery thumbnail: the BEV alone (cropped to the content), drawn at twice ``thumb_px`` without legend or
    title and shrunk, so lines stay crisp; (thumb_px, width <= thumb_px, 3) BGR."""
    big = 2 * thumb_px
    trajs = _trajectories(scene, rec, fail)
    pairs = sorted({(int(a), int(f)) for a, f in zip(fail.agent, fail.agent_frame) if a >= 0})
    bev = render_bev(scene, trajs, view=_content_view(scene, rec, fail, big, range_m), highlight_agents=pairs,
                     footprint_at=_failure_poses(rec, fail), legend=False, title="", ego_speed=False)
    width = max(1, int(round(bev.shape[1] * thumb_px / bev.shape[0])))
    return cv2.resize(bev, (width, thumb_px), interpolation=cv2.INTER_AREA)


_FAIL_CELL = "style='color:#f66'"


def html_table(rows: list[dict[str, str]], small: bool = False) -> str:
    """A factor table as HTML text (failing pass/fail factors red, the kind in its colour)."""
    if not rows:
        return ""
    keys = list(rows[0])
    head = "".join(f"<th>{html.escape(k)}</th>" for k in keys)
    body = []
    for r in rows:
        cells = []
        for k in keys:
            attr = ""
            if k in PASS_FAIL_COLUMNS and r[k] not in ("1", "nan", ""):
                attr = " " + _FAIL_CELL
            elif k in ("#", "kind"):
                b, g, rr = EXPERT_BGR if r.get("kind") == "expert" else FAILURE_BGR.get(r.get("kind", ""),
                                                                                        (200, 200, 200))
                attr = f" style='color:#{rr:02x}{g:02x}{b:02x}'"
            cells.append(f"<td{attr}>{html.escape(r[k])}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table{' class=s' if small else ''}><tr>{head}</tr>{''.join(body)}</table>"


GALLERY_CSS = ("body{font-family:sans-serif;background:#1e1e1e;color:#ddd} a{color:#8cf} "
               "table{border-collapse:collapse;margin-top:4px}"
               "td,th{border:1px solid #555;padding:2px 6px;font-size:12px} .g{display:flex;flex-wrap:wrap}"
               "table.s td,table.s th{font-size:10px;padding:1px 3px} .charts img{margin:4px;background:#fff}"
               ".c{margin:6px;width:%dpx;font-size:11px;word-break:break-all}")


def scene_page(scene_id: str, png_name: str, rows: list[dict[str, str]], mcap: str | None = None,
               gallery: str | None = "../index.html") -> str:
    """The scene's HTML page: the full picture, the factor table (full agent ids) and links (MCAP, gallery)."""
    links = []
    if mcap:
        links.append(f"<a href='{html.escape(mcap)}'>MCAP for Foxglove</a>")
    if gallery:
        links.append(f"<a href='{html.escape(gallery)}'>gallery</a>")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(scene_id)}</title>"
            f"<style>{GALLERY_CSS % 320}</style></head><body><h3>{html.escape(scene_id)}</h3>"
            f"<img src='{html.escape(png_name)}' alt='{html.escape(scene_id)}' style='max-width:100%'>"
            f"{html_table(rows)}<p>Agents marked <i>(inferred)</i> were found geometrically at the TTC step (the "
            f"labeler does not report a TTC agent).</p><p>{' · '.join(links)}</p></body></html>\n")


# ---------------------------------------------------------------------------------------------- MCAP


_SCENE_DT_NS = 100_000_000  # agent frames and the 10 Hz ego poses of a scene


def scene_ego_poses(scene: Scene, until_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """``(time_ns (P,), pose (P, 3))``: the scene's rear-axle poses ``x, y, yaw`` (scene frame) at 10 Hz from the
    first history step (t0 - 1.5 s, so the input camera frames have a pose) through the expert's 4 s, continued
    past them up to ``until_ns`` at the expert's last step (constant speed and yaw rate), since a shard keeps no
    ego pose after 4 s but the agents run to 5 s."""
    hist = np.asarray(scene.obs.ego_history, np.float64)[:, :3]
    fut = np.asarray(scene.expert_future_10hz, np.float64)[:, :3]
    t0 = int(scene.obs.t0_ns)
    poses = [p for p in np.concatenate([hist, fut], axis=0)]
    times = [t0 + (k - (len(hist) - 1)) * _SCENE_DT_NS for k in range(len(poses))]
    if len(poses) >= 2:
        a, b = poses[-2], poses[-1]
        c, s = np.cos(a[2]), np.sin(a[2])
        step = np.array([c * (b[0] - a[0]) + s * (b[1] - a[1]), -s * (b[0] - a[0]) + c * (b[1] - a[1]),
                         np.arctan2(np.sin(b[2] - a[2]), np.cos(b[2] - a[2]))])  # last step in its own frame
        while times[-1] < until_ns:
            p = poses[-1]
            c, s = np.cos(p[2]), np.sin(p[2])
            poses.append(np.array([p[0] + c * step[0] - s * step[1], p[1] + s * step[0] + c * step[1],
                                   p[2] + step[2]]))
            times.append(times[-1] + _SCENE_DT_NS)
    return np.array(times, np.int64), np.array(poses, np.float64).reshape(-1, 3)


def write_scene_mcap(path: str | Path, scene: Scene, rec: dict[str, np.ndarray], fail: Failures | None = None,
                     camera: CameraInfo | None = None) -> None:
    """The scene (ego along its history and the expert, agents per 0.1 s frame, map) plus negatives as an MCAP for
    Foxglove.

    Everything is in the scene frame, published as frame ``map``; ``base_link`` (the rear axle) has a pose at every
    agent frame and camera frame (:func:`scene_ego_poses`), and ``/markers/ego`` draws the ego's box on it. With
    ``camera`` (the calibration of the scene's log) the frames get ``/tf_static`` ``base_link → cam_front`` and
    ``/cam_front/camera_info``, so Foxglove can project the scene into the image. Drivable areas are filled. The
    involved agents (the labeler's collision agents and the inferred TTC agents, :func:`analyse_failures`) are
    magenta; each negative's metadata names its agent (``agent_inferred`` = 1 for an inferred one).
    """
    fail = fail if fail is not None else analyse_failures(scene, rec)
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from dawam_core.io import atomic_path
    from dawam_core.rotation import rotmat_to_quat_xyzw
    from pipeline.log.layout import DRIVABLE_FILL_RGBA, FILL_BELOW_M
    from pipeline.log.write import ProtobufMcap, ego_box_entity, filled_ring

    t0 = int(scene.obs.t0_ns)

    def stamp(msg: Any, t_ns: int) -> None:
        msg.seconds, msg.nanos = divmod(int(t_ns), 1_000_000_000)

    def colour(bgr: tuple[int, int, int], a: float = 1.0) -> Color:
        return Color(r=bgr[2] / 255, g=bgr[1] / 255, b=bgr[0] / 255, a=a)

    def line(kind: int, xy: np.ndarray, rgba: Color, thickness: float = 0.15, z: float = 0.0) -> LinePrimitive:
        ln = LinePrimitive(type=kind, thickness=thickness, color=rgba)
        ln.pose.orientation.w = 1.0
        ln.points.extend([Point3(x=float(x), y=float(y), z=z) for x, y in np.asarray(xy, np.float64).tolist()])
        return ln

    w = scene.world
    layers = np.asarray(w.map_poly_layer).astype(str)
    ids = np.asarray(w.map_poly_id).astype(str)
    st, va = np.asarray(w.agent_states, np.float64), np.asarray(w.agent_valid, bool)
    cam_t = [t0 - (len(scene.obs.camera_jpegs) - 1 - k) * 500_000_000 for k in range(len(scene.obs.camera_jpegs))]
    pose_t, poses = scene_ego_poses(scene, t0 + (st.shape[0] - 1) * _SCENE_DT_NS)
    t_first = int(min(pose_t[0], *cam_t)) if cam_t else int(pose_t[0])
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        writer = ProtobufMcap(f)
        timeline: list[tuple[int, int, str, Any]] = []  # (log time, rank at equal times, topic, message)
        # static: the ego's box on base_link; the camera extrinsic and calibration (when known)
        timeline.append((t_first, 0, "/markers/ego", SceneUpdate(entities=[
            ego_box_entity(scene.ego_spec, "rear_axle", t_first)])))
        if camera is not None:
            ext = np.asarray(camera.ego_from_cam, np.float64)
            tf = FrameTransform(parent_frame_id="base_link", child_frame_id=camera.frame_id)
            stamp(tf.timestamp, t_first)
            tf.translation.x, tf.translation.y, tf.translation.z = ext[:3, 3].tolist()
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = rotmat_to_quat_xyzw(ext[:3, :3]).tolist()
            timeline.append((t_first, 0, "/tf_static", tf))
            K = np.asarray(camera.K, np.float64)
            calib = CameraCalibration(frame_id=camera.frame_id, width=int(camera.width), height=int(camera.height),
                                      distortion_model="plumb_bob", D=[0.0] * 5, K=K.ravel().tolist(),
                                      R=np.eye(3).ravel().tolist(),
                                      P=np.concatenate([K, np.zeros((3, 1))], axis=1).ravel().tolist())
            stamp(calib.timestamp, t_first)
            timeline.append((t_first, 0, "/cam_front/camera_info", calib))
        # map once at t0 (the scene frame is 2-D: z = 0), drivable areas filled
        for topic, sel, kind, rgb in (("/map/drivable_area", ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA"),
                                       LinePrimitive.LINE_LOOP, (80, 200, 80)),
                                      ("/map/lanes", ("LANE", "LANE_CONNECTOR"), LinePrimitive.LINE_LOOP,
                                       (220, 220, 220)),
                                      ("/map/crosswalks", ("CROSSWALK",), LinePrimitive.LINE_LOOP, (255, 255, 255))):
            upd = SceneUpdate()
            for m in np.flatnonzero(np.isin(layers, sel)).tolist():
                ring = w.polygon(m)
                fill = [filled_ring(ring, np.full(len(ring), -FILL_BELOW_M), DRIVABLE_FILL_RGBA)] \
                    if topic == "/map/drivable_area" else []
                ent = upd.entities.add(frame_id="map", id=f"{layers[m]}/{ids[m]}",
                                       lines=[line(kind, ring, colour(rgb), 0.1)], triangles=fill,
                                       metadata=[KeyValuePair(key="layer", value=layers[m])])
                stamp(ent.timestamp, t0)
            if topic == "/map/lanes":
                off = np.asarray(scene.lane_center_offsets)
                for j, (a, b) in enumerate(zip(off[:-1].tolist(), off[1:].tolist())):
                    ent = upd.entities.add(frame_id="map", id=f"center/{scene.lane_center_id[j]}", lines=[
                        line(LinePrimitive.LINE_STRIP, scene.lane_center_xy[a:b], colour((50, 215, 255), 0.7), 0.08)])
                    stamp(ent.timestamp, t0)
            timeline.append((t0, 0, topic, upd))
        # planning: expert and negatives (one colour per failure kind), once at t0
        upd = SceneUpdate()
        ent = upd.entities.add(frame_id="map", id="expert", lines=[line(
            LinePrimitive.LINE_STRIP, np.concatenate([np.zeros((1, 2)), scene.expert_future[:, :2]]),
            colour(EXPERT_BGR), 0.25, 0.1)])
        stamp(ent.timestamp, t0)
        timeline.append((t0, 0, "/planning/expert", upd))
        upd = SceneUpdate()
        for i in range(len(rec["dist_m"])):
            kind = str(rec["failure"][i])
            ent = upd.entities.add(
                frame_id="map", id=f"negative/{i + 1}",
                lines=[line(LinePrimitive.LINE_STRIP, np.concatenate([np.zeros((1, 2)), rec["poses"][i][:, :2]]),
                            colour(FAILURE_BGR.get(kind, (200, 200, 200))), 0.15, 0.12)],
                metadata=[KeyValuePair(key="failure", value=kind),
                          KeyValuePair(key="dist_m", value=f"{float(rec['dist_m'][i]):.3f}"),
                          KeyValuePair(key="first_failure_s", value=f"{float(rec['first_failure_s'][i]):.1f}"),
                          KeyValuePair(key="agent_id", value=fail.agent_id[i]),
                          KeyValuePair(key="agent_inferred", value=str(int(fail.inferred[i]))),
                          KeyValuePair(key="source", value=str(rec["source"][i]))])
            stamp(ent.timestamp, t0)
        timeline.append((t0, 0, "/planning/negatives", upd))
        # ego poses, agents every 0.1 s and the camera frames; then everything in time order
        tokens, types = np.asarray(w.agent_tokens).astype(str), np.asarray(w.agent_types).astype(str)
        highlight = set(fail.agent[fail.agent >= 0].tolist())
        for t, p in zip(pose_t.tolist(), poses.tolist()):
            tf = FrameTransform(parent_frame_id="map", child_frame_id="base_link")
            stamp(tf.timestamp, t)
            tf.translation.x, tf.translation.y = p[0], p[1]
            tf.rotation.z, tf.rotation.w = float(np.sin(p[2] / 2)), float(np.cos(p[2] / 2))
            timeline.append((t, 1, "/tf", tf))
        for f in range(st.shape[0]):
            t = t0 + f * _SCENE_DT_NS
            upd = SceneUpdate()
            dele = upd.deletions.add(type=SceneEntityDeletion.ALL)
            stamp(dele.timestamp, t)
            for a in np.flatnonzero(va[f]).tolist():
                s = st[f, a]
                rgb = HIGHLIGHT_BGR if a in highlight else ((40, 170, 240) if types[a] in STATIC_TYPES
                                                           else (230, 150, 60))
                cube = CubePrimitive(color=colour(rgb, 0.7))
                cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = (
                    float(s[SceneAgentCol.CX]), float(s[SceneAgentCol.CY]), 0.8)
                cube.pose.orientation.z = float(np.sin(s[SceneAgentCol.YAW] / 2))
                cube.pose.orientation.w = float(np.cos(s[SceneAgentCol.YAW] / 2))
                cube.size.x, cube.size.y, cube.size.z = float(s[SceneAgentCol.LENGTH]), float(
                    s[SceneAgentCol.WIDTH]), 1.6
                ent = upd.entities.add(frame_id="map", id=tokens[a], cubes=[cube],
                                       metadata=[KeyValuePair(key="category", value=types[a])])
                stamp(ent.timestamp, t)
            timeline.append((t, 2, "/markers/annotations", upd))
        for t, jpg in zip(cam_t, scene.obs.camera_jpegs):
            img = CompressedImage(frame_id=camera.frame_id if camera is not None else "cam_front", data=bytes(jpg),
                                  format="jpeg")
            stamp(img.timestamp, t)
            timeline.append((t, 3, "/cam_front/image_rect_compressed", img))
        for t, _, topic, msg in sorted(timeline, key=lambda r: (r[0], r[1])):  # stable: keeps insertion order
            writer.write(topic, msg, t)
        writer.finish()


# ---------------------------------------------------------------------------------------------- summary


def summarise(table: NegativeTable) -> dict[str, Any]:
    """Counts over every mined scene: per failure kind, distances, negatives per scene, source."""
    dists, kinds, per_scene, src = [], [], [], []
    for sid in table.scene_ids:
        rec = table.record(sid)
        dists.append(rec["dist_m"])
        kinds.append(rec["failure"])
        src.append(rec["source"])
        per_scene.append(len(rec["dist_m"]))
    d = np.concatenate(dists) if dists else np.zeros(0)
    k = np.concatenate(kinds) if kinds else np.zeros(0, str)
    s = np.concatenate(src) if src else np.zeros(0, str)
    n = np.array(per_scene, np.int64)
    q = (np.quantile(d, [0.1, 0.5, 0.9]).tolist() if len(d) else [float("nan")] * 3)
    return {
        "scenes": int(len(n)), "scenes_with_negatives": int(np.count_nonzero(n)),
        "fraction_with_negatives": float(np.count_nonzero(n) / len(n)) if len(n) else float("nan"),
        "negatives": int(n.sum()), "per_kind": {name: int(np.count_nonzero(k == name)) for name in FAILURE_NAMES},
        "from_perturbation": int(np.count_nonzero(s == "perturbation")),
        "dist_m_p10_p50_p90": q, "negatives_per_scene_mean": float(n.mean()) if len(n) else float("nan"),
        "_dist": d, "_per_scene": n, "_kinds": k,
    }


def summary_table(summ: dict[str, Any]) -> str:
    """The summary as a plain-text table (what the terminal shows)."""
    lines = [f"{'scenes':<28}{summ['scenes']:>10}",
             f"{'scenes with >= 1 negative':<28}{summ['scenes_with_negatives']:>10}"
             f"  ({100 * summ['fraction_with_negatives']:.1f} %)" if summ["scenes"] else "",
             f"{'negatives':<28}{summ['negatives']:>10}",
             f"{'  from perturbations':<28}{summ['from_perturbation']:>10}",
             f"{'negatives per scene (mean)':<28}{summ['negatives_per_scene_mean']:>10.2f}",
             "distance to expert p10/p50/p90 (m): " + " / ".join(f"{v:.2f}" for v in summ["dist_m_p10_p50_p90"]),
             f"{'failure kind':<28}{'count':>10}{'share':>9}"]
    tot = max(summ["negatives"], 1)
    for name, c in summ["per_kind"].items():
        lines.append(f"  {name:<26}{c:>10}{100 * c / tot:>8.1f}%")
    return "\n".join(x for x in lines if x)


def write_charts(summ: dict[str, Any], out_dir: Path, max_per_scene: int | None = None) -> list[Path]:
    """Bar/histogram PNGs with matplotlib (Agg backend): failure kinds, distance to expert, negatives per scene, each
    with a title and axis titles; the negatives-per-scene axis ends at the largest count seen (``max_per_scene`` is
    accepted for compatibility and only caps it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    out_dir.mkdir(parents=True, exist_ok=True)
    rgb = {k: (v[2] / 255, v[1] / 255, v[0] / 255) for k, v in FAILURE_BGR.items()}
    per_scene = np.asarray(summ["_per_scene"], np.int64)
    top = int(per_scene.max()) if len(per_scene) else 0
    if max_per_scene is not None:
        top = min(top, int(max_per_scene)) if len(per_scene) else 0

    def kinds(ax: Any) -> None:
        names = list(summ["per_kind"])
        ax.bar(names, list(summ["per_kind"].values()), color=[rgb[k] for k in names])
        ax.set_xlabel("primary failure kind")
        ax.set_ylabel("negatives")

    def dist(ax: Any) -> None:
        d = np.asarray(summ["_dist"], np.float64)
        ax.hist(d, bins=20, range=(0.0, max(float(d.max()) if len(d) else 1.0, 1e-3)), color="#4a90d9")
        ax.set_xlabel("distance to the expert (m)")
        ax.set_ylabel("negatives")

    def per(ax: Any) -> None:
        ax.hist(per_scene, bins=np.arange(top + 2) - 0.5, color="#d9904a")
        ax.set_xlim(-0.5, top + 0.5)
        ax.set_xlabel("negatives in the scene")
        ax.set_ylabel("scenes")

    paths = []
    charts = [("failure_kinds.png", "negatives by primary failure kind", kinds),
              ("distance_to_expert.png", "distance to the expert", dist),
              ("negatives_per_scene.png", f"negatives per scene ({len(per_scene)} scenes)", per)]
    for name, title, draw in charts:
        fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
        draw(ax)
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        if name == "negatives_per_scene.png":
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title(title)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out_dir / name
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)
    return paths
