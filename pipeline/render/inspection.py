"""Pictures and exports of mined negatives: the BEV + factor-table picture of a scene, its HTML page, the per-scene
MCAP for Foxglove, the summary table and charts (``dawam-pipeline inspect`` is :mod:`pipeline.stages.inspect`)."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.formats.negatives import NegativeTable
from pipeline.mining import FAILURE_NAMES
from pipeline.pdm.labels import PASS_FAIL_COLUMNS
from pipeline.render.bev import EXPERT_BGR, FAILURE_BGR, HIGHLIGHT_BGR, Trajectory, default_view, render_bev
from pipeline.types import LOG_DT_S, STATIC_TYPES, Scene, SceneAgentCol

TABLE_COLUMNS = ("NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS")  # the picture's factor table, NAVSIM order + DDC
_FONT = cv2.FONT_HERSHEY_SIMPLEX


# ---------------------------------------------------------------------------------------------- one picture


def _trajectories(scene: Scene, rec: dict[str, np.ndarray]) -> list[Trajectory]:
    """Negatives farthest first (the closest on top), then the expert on top of everything."""
    out = []
    for i in range(len(rec["dist_m"]))[::-1]:
        kind = str(rec["failure"][i])
        out.append(Trajectory(rec["poses"][i], FAILURE_BGR.get(kind, (200, 200, 200)), kind, tag=str(i + 1)))
    return out + [Trajectory(scene.expert_future, EXPERT_BGR, "expert", dashed=True)]


def _failure_poses(rec: dict[str, np.ndarray]) -> list[tuple[np.ndarray, tuple[int, int, int]]]:
    """Rear-axle pose of each negative at its first failure (interpolated on the 0.5 s poses, t0 = origin)."""
    out = []
    t_knots = 0.5 * np.arange(0, 9)
    for i in range(len(rec["dist_m"])):
        t = float(rec["first_failure_s"][i])
        if not np.isfinite(t):
            continue
        p = np.concatenate([np.zeros((1, 3)), np.asarray(rec["poses"][i], np.float64)], 0)
        yaw = np.unwrap(p[:, 2])
        pose = np.array([np.interp(t, t_knots, p[:, 0]), np.interp(t, t_knots, p[:, 1]), np.interp(t, t_knots, yaw)])
        out.append((pose, FAILURE_BGR.get(str(rec["failure"][i]), (200, 200, 200))))
    return out


def _fmt(v: float) -> str:
    return "nan" if not np.isfinite(v) else (f"{v:.0f}" if v in (0.0, 1.0) else f"{v:.2f}")


def table_rows(rec: dict[str, np.ndarray], columns: list[str]) -> list[dict[str, str]]:
    """Factor table of one scene: the expert, then one row per negative (strings, for the panel and HTML)."""
    col = {c: i for i, c in enumerate(columns)}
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
        rows.append({"#": str(i + 1), "kind": str(rec["failure"][i]), "src": src, "d[m]": f"{rec['dist_m'][i]:.2f}",
                     "t[s]": "" if not np.isfinite(t) else f"{t:.1f}", "agent": str(rec["agent_id"][i])[:10],
                     **{c: _fmt(float(rec["labels"][i, col[c]])) for c in TABLE_COLUMNS}})
    return rows


def _panel(rows: list[dict[str, str]], width: int, height: int, cams: list[np.ndarray], title: str) -> np.ndarray:
    img = np.full((height, width, 3), (28, 28, 28), np.uint8)
    y = 8
    if cams:
        w_each = (width - 8 * (len(cams) + 1)) // len(cams)
        x = 8
        hmax = 0
        for c in cams:
            h = max(1, int(round(c.shape[0] * w_each / c.shape[1])))
            img[y:y + h, x:x + w_each] = cv2.resize(c, (w_each, h), interpolation=cv2.INTER_AREA)[: height - y]
            x += w_each + 8
            hmax = max(hmax, h)
        cv2.putText(img, "t0-0.5 s", (12, y + 16), _FONT, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(img, "t0", (16 + w_each, y + 16), _FONT, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        y += hmax + 10
    cv2.putText(img, title, (8, y + 14), _FONT, 0.45, (235, 235, 235), 1, cv2.LINE_AA)
    y += 26
    keys = ["#", "kind", "d[m]", "t[s]", *TABLE_COLUMNS, "src", "agent"]
    widths = {"#": 24, "kind": 74, "d[m]": 42, "t[s]": 34, "src": 150, "agent": 80}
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
    for r in rows:
        y += 18
        if y > height - 6:
            break
        colour = EXPERT_BGR if r["kind"] == "expert" else FAILURE_BGR.get(r["kind"], (200, 200, 200))
        for k in keys:
            c = colour if k in ("#", "kind") else (225, 225, 225)
            if k in PASS_FAIL_COLUMNS and r[k] not in ("1", "nan"):
                c = (90, 90, 255)  # a failing / partial factor stands out
            cv2.putText(img, r[k], (xs[k], y), _FONT, scale, c, 1, cv2.LINE_AA)
    return img


def render_scene(scene: Scene, rec: dict[str, np.ndarray], columns: list[str], *, size_px: int = 800,
                 range_m: float = 60.0, with_camera: bool = True) -> np.ndarray:
    """The full inspect picture of one scene: BEV (left) and a panel with camera frames and the factor table."""
    trajs = _trajectories(scene, rec)
    # highlight the agent of the closest negative that involves one, at its failure step
    hi, hf = -1, 0
    with_agent = np.flatnonzero(np.asarray(rec["agent_index"]) >= 0)
    if len(with_agent):
        j = int(with_agent[0])
        hi = int(rec["agent_index"][j])
        t = float(rec["first_failure_s"][j])
        hf = int(round(t / LOG_DT_S)) if np.isfinite(t) else 0
    bev = render_bev(scene, trajs, view=default_view(size_px, range_m), highlight_agent=hi,
                     highlight_frame=hf, footprint_at=_failure_poses(rec), title=scene.scene_id)
    cams = []
    if with_camera:
        for jpg in scene.obs.camera_jpegs:
            im = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR) if jpg else None
            if im is not None:
                cams.append(im)
    n = len(rec["dist_m"])
    title = (f"{n} negative{'s' if n != 1 else ''}; labelled {int(rec['bank_candidates'])} bank + "
             f"{int(rec['perturb_candidates'])} perturbed")
    if hi >= 0:
        title += f"; magenta = agent {str(scene.world.agent_tokens[hi])[:10]}"
    panel = _panel(table_rows(rec, columns), int(size_px * 0.85), size_px, cams, title)
    return np.concatenate([bev, panel], axis=1)


def png_bytes(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _html_table(rows: list[dict[str, str]]) -> str:
    keys = list(rows[0])
    head = "".join(f"<th>{html.escape(k)}</th>" for k in keys)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(r[k])}</td>" for k in keys) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


GALLERY_CSS = ("body{font-family:sans-serif;background:#1e1e1e;color:#ddd} a{color:#8cf} "
               "table{border-collapse:collapse}"
        "td,th{border:1px solid #555;padding:2px 6px;font-size:12px} .g{display:flex;flex-wrap:wrap}"
        ".c{margin:4px;width:%dpx;font-size:11px;word-break:break-all}")


def scene_page(scene_id: str, png_name: str, rows: list[dict[str, str]]) -> str:
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(scene_id)}</title>"
            f"<style>{GALLERY_CSS % 320}</style></head><body><h3>{html.escape(scene_id)}</h3>"
            f"<img src='{html.escape(png_name)}' style='max-width:100%'>{_html_table(rows)}"
            "<p><a href='../index.html'>gallery</a></p></body></html>\n")


# ---------------------------------------------------------------------------------------------- MCAP


def write_scene_mcap(path: str | Path, scene: Scene, rec: dict[str, np.ndarray]) -> None:
    """The scene (ego along the expert, agents per 0.1 s frame, map) plus negatives as an MCAP for Foxglove.

    Everything is in the scene frame, published as frame ``map``; ``base_link`` follows the expert at 10 Hz.
    """
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap_protobuf.writer import Writer

    from dawam_core.io import atomic_path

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
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        writer = Writer(f)
        # map once at t0
        for topic, sel, kind, rgb in (("/map/drivable_area", ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA"),
                                       LinePrimitive.LINE_LOOP, (80, 200, 80)),
                                      ("/map/lanes", ("LANE", "LANE_CONNECTOR"), LinePrimitive.LINE_LOOP,
                                       (220, 220, 220)),
                                      ("/map/crosswalks", ("CROSSWALK",), LinePrimitive.LINE_LOOP, (255, 255, 255))):
            upd = SceneUpdate()
            for m in np.flatnonzero(np.isin(layers, sel)).tolist():
                ent = upd.entities.add(frame_id="map", id=f"{layers[m]}/{ids[m]}",
                                       lines=[line(kind, w.polygon(m), colour(rgb), 0.1)],
                                       metadata=[KeyValuePair(key="layer", value=layers[m])])
                stamp(ent.timestamp, t0)
            if topic == "/map/lanes":
                off = np.asarray(scene.lane_center_offsets)
                for j, (a, b) in enumerate(zip(off[:-1].tolist(), off[1:].tolist())):
                    ent = upd.entities.add(frame_id="map", id=f"center/{scene.lane_center_id[j]}", lines=[
                        line(LinePrimitive.LINE_STRIP, scene.lane_center_xy[a:b], colour((50, 215, 255), 0.7), 0.08)])
                    stamp(ent.timestamp, t0)
            writer.write_message(topic, upd, log_time=t0, publish_time=t0)
        # planning: expert and negatives (one colour per failure kind), once at t0
        upd = SceneUpdate()
        ent = upd.entities.add(frame_id="map", id="expert", lines=[line(
            LinePrimitive.LINE_STRIP, np.concatenate([np.zeros((1, 2)), scene.expert_future[:, :2]]),
            colour(EXPERT_BGR), 0.25, 0.1)])
        stamp(ent.timestamp, t0)
        writer.write_message("/planning/expert", upd, log_time=t0, publish_time=t0)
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
                          KeyValuePair(key="agent_id", value=str(rec["agent_id"][i])),
                          KeyValuePair(key="source", value=str(rec["source"][i]))])
            stamp(ent.timestamp, t0)
        writer.write_message("/planning/negatives", upd, log_time=t0, publish_time=t0)
        # ego pose along the expert and agents, every 0.1 s
        fut = np.concatenate([np.zeros((1, 3)), np.asarray(scene.expert_future_10hz, np.float64)], 0)
        st, va = np.asarray(w.agent_states, np.float64), np.asarray(w.agent_valid, bool)
        tokens, types = np.asarray(w.agent_tokens).astype(str), np.asarray(w.agent_types).astype(str)
        highlight = set(np.asarray(rec["agent_index"])[np.asarray(rec["agent_index"]) >= 0].tolist())
        for f in range(st.shape[0]):
            t = t0 + f * 100_000_000
            if f < len(fut):
                tf = FrameTransform(parent_frame_id="map", child_frame_id="base_link")
                stamp(tf.timestamp, t)
                tf.translation.x, tf.translation.y = float(fut[f, 0]), float(fut[f, 1])
                tf.rotation.z, tf.rotation.w = float(np.sin(fut[f, 2] / 2)), float(np.cos(fut[f, 2] / 2))
                writer.write_message("/tf", tf, log_time=t, publish_time=t)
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
            writer.write_message("/markers/annotations", upd, log_time=t, publish_time=t)
        for k, jpg in enumerate(scene.obs.camera_jpegs):
            t = t0 - (len(scene.obs.camera_jpegs) - 1 - k) * 500_000_000
            img = CompressedImage(frame_id="cam_front", data=bytes(jpg), format="jpeg")
            stamp(img.timestamp, t)
            writer.write_message("/cam_front/image_rect_compressed", img, log_time=t, publish_time=t)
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


def write_charts(summ: dict[str, Any], out_dir: Path, max_per_scene: int) -> list[Path]:
    """Bar/histogram PNGs with matplotlib (Agg backend): failure kinds, distance to expert, negatives per scene."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    rgb = {k: (v[2] / 255, v[1] / 255, v[0] / 255) for k, v in FAILURE_BGR.items()}
    paths = []
    charts = [
        ("failure_kinds.png", "failure kinds", lambda ax: ax.bar(list(summ["per_kind"]),
                                                                         list(summ["per_kind"].values()),
                                                                  color=[rgb[k] for k in summ["per_kind"]])),
        ("distance_to_expert.png", "distance to expert (m)",
         lambda ax: ax.hist(summ["_dist"], bins=20, color="#4a90d9")),
        ("negatives_per_scene.png", "negatives per scene",
         lambda ax: ax.hist(summ["_per_scene"], bins=np.arange(max_per_scene + 2) - 0.5, color="#d9904a")),
    ]
    for name, title, draw in charts:
        fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
        draw(ax)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out_dir / name
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)
    return paths


