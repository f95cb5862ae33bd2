"""Labels on the real Argoverse 2 logs: the expert is (almost) always safe; shifted experts fail where they must."""

from __future__ import annotations

import numpy as np
import pytest

from bank.augment import perturb_lateral
from pipeline.pdm import LabelCol, build_context, score
from pipeline.scenes import cut_scenes
from tests.conftest import shared_data

pytest.importorskip("pyarrow", reason="the av2 extra (pyarrow) is needed to read Argoverse 2 logs")


@pytest.fixture(scope="module")
def av2_scenes():
    from pipeline.sources.av2 import import_av2_log

    root = shared_data("av2")
    scenes = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        log = import_av2_log(d, render_camera=True)
        scenes += cut_scenes(log)[0]
    return scenes


def _off_road_independent(scene, ctx, cand: np.ndarray) -> bool:
    """DAC recomputed independently: simulate like the labeler, then test the four ego corners of every step
    against the drivable polygons with pipeline.geometry's own strict point-in-polygon."""
    from pipeline.geometry import points_in_polygon
    from pipeline.pdm.context import SIM_TIMES_S
    from pipeline.pdm.simulate import resample_poses, simulate
    from pipeline.types import DRIVABLE_LAYERS

    poses = np.concatenate([np.zeros((1, 3)), cand])[None]
    times = np.arange(len(poses[0])) * 0.5
    st = simulate(resample_poses(poses, times, SIM_TIMES_S), ctx.init_state, ctx.ego)[0]
    e = scene.ego_spec
    c, s_ = np.cos(st[:, 2]), np.sin(st[:, 2])
    cx = st[:, 0] + e.rear_axle_to_center_m * c
    cy = st[:, 1] + e.rear_axle_to_center_m * s_
    hl, hw = e.length_m / 2, e.width_m / 2
    corners = np.concatenate([np.stack([cx + dl * c - dw * s_, cy + dl * s_ + dw * c], -1)
                              for dl, dw in ((hl, hw), (hl, -hw), (-hl, hw), (-hl, -hw))])
    w = scene.world
    inside = np.zeros(len(corners), bool)
    for m in range(len(w.map_poly_layer)):
        if w.map_poly_layer[m] in DRIVABLE_LAYERS:
            inside |= points_in_polygon(corners, w.polygon(m))
    return bool((~inside).any())


def test_expert_labels_and_shifted_copies(av2_scenes):
    assert len(av2_scenes) >= 30
    experts, shifted = [], {o: [] for o in (-8.0, 8.0, -20.0, 20.0)}
    must_fail = checked = 0
    for s in av2_scenes:
        ctx = build_context(s.world, ego=s.ego_spec)
        exp = s.expert_future.astype(np.float64)
        cands = np.concatenate([exp[None]] + [perturb_lateral(exp[None], o) for o in shifted])
        lab = score(ctx, cands).matrix(np.float64)
        experts.append(lab[0])
        for k, o in enumerate(shifted, start=1):
            shifted[o].append(lab[k])
            off = _off_road_independent(s, ctx, cands[k])
            must_fail += off
            assert (lab[k, LabelCol.DAC] == 0) == off, f"{s.scene_id}: shift {o} m: DAC disagrees with geometry"
        checked += 1
    experts = np.array(experts)
    safe = np.mean((experts[:, LabelCol.NC] == 1) & (experts[:, LabelCol.DAC] == 1))
    print(f"AV2: {len(av2_scenes)} scenes, expert NC = DAC = 1 in {safe:.1%}; {must_fail} of "
          f"{4 * len(av2_scenes)} shifted copies leave the road, DAC agreeing with an independent corner test")
    assert must_fail > 0
    assert safe >= 0.95
    # 8 m sideways leaves the road or hits something in a clear share of scenes
    for o, rows in ((o, shifted[o]) for o in (-8.0, 8.0)):
        rows = np.array(rows)
        fail = np.mean((rows[:, LabelCol.DAC] == 0) | (rows[:, LabelCol.NC] < 1))
        assert fail >= 0.3, f"shift {o} m: only {fail:.0%} of scenes fail DAC or NC"
        # a failing DAC or NC zeroes the PDMS (multipliers)
        bad = (rows[:, LabelCol.DAC] == 0) | (rows[:, LabelCol.NC] == 0)
        assert np.all(rows[bad, LabelCol.PDMS] == 0)
