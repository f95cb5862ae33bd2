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
    from pipeline.av2 import import_av2_log

    root = shared_data("av2")
    scenes = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        log = import_av2_log(d, render_camera=True)
        scenes += cut_scenes(log)[0]
    return scenes


def test_expert_labels_and_shifted_copies(av2_scenes):
    assert len(av2_scenes) >= 30
    experts, shifted = [], {o: [] for o in (-8.0, 8.0)}
    for s in av2_scenes:
        ctx = build_context(s.world, ego=s.ego_spec)
        exp = s.expert_future.astype(np.float64)
        cands = np.concatenate([exp[None]] + [perturb_lateral(exp[None], o) for o in shifted])
        lab = score(ctx, cands).matrix(np.float64)
        experts.append(lab[0])
        for k, o in enumerate(shifted, start=1):
            shifted[o].append(lab[k])
    experts = np.array(experts)
    safe = np.mean((experts[:, LabelCol.NC] == 1) & (experts[:, LabelCol.DAC] == 1))
    print(f"AV2: {len(av2_scenes)} scenes, expert NC = DAC = 1 in {safe:.1%}")
    assert safe >= 0.95
    # 8 m sideways leaves the road or hits something in a clear share of scenes
    for o, rows in shifted.items():
        rows = np.array(rows)
        fail = np.mean((rows[:, LabelCol.DAC] == 0) | (rows[:, LabelCol.NC] < 1))
        assert fail >= 0.3, f"shift {o} m: only {fail:.0%} of scenes fail DAC or NC"
        # a failing DAC or NC zeroes the PDMS (multipliers)
        bad = (rows[:, LabelCol.DAC] == 0) | (rows[:, LabelCol.NC] == 0)
        assert np.all(rows[bad, LabelCol.PDMS] == 0)
