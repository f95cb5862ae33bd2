"""The demo's HTML report: dataset summary, mined negatives, training curves, the evaluation table and BEV pictures
of planned vs expert trajectories on test scenes."""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from dawam.losses import LOSS_TERMS
from dawam_core.io import atomic_write_text
from pipeline.pdm.labels import REPORT_COLUMNS

COLOURS_BGR = {"dawam": (40, 40, 220), "expert": (40, 160, 40), "constant_velocity": (0, 140, 255)}


def _read_json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.exists() else {}


def _table_html(rows: list[list[Any]], header: list[str]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def training_curves(metrics_path: Path, out_png: Path) -> bool:
    """Loss terms and validation PDMS over steps (matplotlib, Agg)."""
    if not metrics_path.exists():
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train, val = [], []
    for line in metrics_path.read_text().splitlines():
        rec = json.loads(line)
        (train if rec.get("kind") == "train" else val).append(rec)
    if not train:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    steps = [r["step"] for r in train]
    for key in ("total",) + LOSS_TERMS:
        if key in train[0]:
            axes[0].plot(steps, [r[key] for r in train], label=key, lw=1.2)
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("loss")
    axes[0].set_yscale("log")
    axes[0].legend(fontsize=8)
    axes[0].set_title("training losses by term")
    if val:
        axes[1].plot([r["step"] for r in val], [r["val_PDMS"] for r in val], "o-", label="PDMS")
        for k in ("val_NC", "val_DAC", "val_EP", "val_TTC"):
            axes[1].plot([r["step"] for r in val], [r[k] for r in val], lw=0.8, label=k[4:])
        axes[1].legend(fontsize=8)
    axes[1].set_xlabel("step")
    axes[1].set_ylabel("×100")
    axes[1].set_title("validation")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return True


def plan_pictures(out: Path, pictures_dir: Path, count: int = 4) -> list[str]:
    """BEV PNGs of planned vs expert vs constant velocity on the first test scenes."""
    import cv2

    from dawam.evaluate import batch_inputs, constant_velocity_trajectory
    from dawam.run import load_run
    from pipeline.formats.shard import SceneDataset
    from pipeline.render.bev import render_bev

    model, cfg, _ = load_run(out / "run", "best")
    ds = SceneDataset(out / "shards", "test")
    names = []
    step = max(1, len(ds) // count)
    for i in list(range(0, len(ds), step))[:count]:
        scene = ds[i]
        plan = model.plan(batch_inputs([scene.obs], cfg.model.image_hw, cfg.model.camera_crop)).trajectory[0].numpy()
        img = render_bev(scene, [
            (np.asarray(scene.expert_future, np.float64), COLOURS_BGR["expert"], "expert", True),
            (constant_velocity_trajectory(scene.obs), COLOURS_BGR["constant_velocity"], "constant velocity", False),
            (plan.astype(np.float64), COLOURS_BGR["dawam"], "DA-WAM plan", False),
        ], size_px=520, range_m=50.0)
        name = f"plan_{i:04d}.png"
        pictures_dir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(pictures_dir / name), img)
        names.append(name)
    ds.close()
    return names


def write_report(out: str | Path) -> Path:
    out = Path(out)
    rep = out / "report"
    rep.mkdir(parents=True, exist_ok=True)
    sections = []
    conv = _read_json(out / "shards" / "manifest.json")
    bank = _read_json(out / "bank" / "manifest.json")
    lab = _read_json(out / "labels" / "manifest.json")
    neg = _read_json(out / "negatives" / "manifest.json")
    counts = conv.get("counts", {})
    rows = [["logs", counts.get("logs_converted")], ["scenes", counts.get("scenes")],
            ["scenes by split", ", ".join(f"{k}: {v}" for k, v in counts.get("scenes_by_split", {}).items())],
            ["bank entries", bank.get("counts", {}).get("entries")],
            ["vocabularies", bank.get("counts", {}).get("vocabularies")],
            ["labelled scenes × candidates", f"{lab.get('counts', {}).get('scenes')} × "
                                             f"{lab.get('counts', {}).get('candidates')}"],
            ["expert mean PDMS (labels)", f"{(lab.get('counts', {}).get('expert_pdms_mean') or 0):.3f}"]]
    ncount = neg.get("counts", {})
    for k in ("scenes", "scenes_with_negatives", "negatives"):
        if k in ncount:
            rows.append([f"mining: {k.replace('_', ' ')}", ncount[k]])
    if "per_kind" in ncount:
        per_kind = ", ".join(f"{k}: {v}" for k, v in ncount["per_kind"].items())
        rows.append(["mining: negatives by failure kind", per_kind])
    sections.append("<h2>Dataset</h2>" + _table_html(rows, ["", ""]))

    table = _read_json(out / "eval" / "table.json")
    if table:
        from dawam.evaluate import METHODS

        cols = list(REPORT_COLUMNS)

        order = [m for m in METHODS if m in table["table"]] + [m for m in table["table"] if m not in METHODS]
        trs = [[m] + [f"{table['table'][m][c]:.1f}" for c in cols] for m in order]
        sections.append(f"<h2>Evaluation on the test split ({table['num_scenes']} scenes)</h2>"
                        + _table_html(trs, ["method"] + cols)
                        + "<p>Non-reactive PDM scoring of each method's trajectory (×100, mean over scenes); "
                          "<code>oracle_vocab</code> is the best vocabulary entry by its labels, "
                          "<code>expert</code> the logged driver.</p>")
    if training_curves(out / "run" / "metrics.jsonl", rep / "training.png"):
        sections.append("<h2>Training</h2><img src='training.png'>")
    try:
        pics = plan_pictures(out, rep)
        imgs = "".join(f"<a href='{p}'><img src='{p}' width='360'></a>" for p in pics)
        sections.append("<h2>Planned vs expert on test scenes</h2><p>green dashed: expert; red: DA-WAM; orange: "
                        "constant velocity.</p>" + imgs)
    except Exception as e:  # noqa: BLE001 - a missing picture must not hide the rest of the report
        sections.append(f"<h2>Planned vs expert</h2><p>not available: {html.escape(str(e))}</p>")
    insp = out / "inspect"
    if (insp / "index.html").exists():
        charts = sorted((insp / "charts").glob("*.png"))
        for c in charts:
            shutil.copy2(c, rep / f"inspect_{c.name}")
        imgs = "".join(f"<img src='inspect_{c.name}' width='360'>" for c in charts)
        sections.append("<h2>Mined hard negatives</h2><p><a href='../inspect/index.html'>open the gallery</a></p>"
                        + imgs)
    demo_state = _read_json(out / "demo_state.json")
    if demo_state.get("seconds"):
        sections.append("<h2>Stage times</h2>" + _table_html(
            [[k, f"{v:.1f} s"] for k, v in demo_state["seconds"].items()], ["stage", "wall time"]))
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>DA-WAM demo report</title><style>"
            "body{font-family:sans-serif;max-width:1150px;margin:2em auto;color:#222}"
            "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 10px;"
            "text-align:right}td:first-child,th:first-child{text-align:left}img{margin:4px;border:1px solid #ddd}"
            "</style></head><body><h1>DA-WAM demo report</h1>" + "".join(sections) + "</body></html>\n")
    atomic_write_text(rep / "index.html", page)
    return rep / "index.html"
