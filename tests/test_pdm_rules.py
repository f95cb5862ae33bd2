"""One hand-built scene per PDM rule, with exact expected values; FCL vs an independent SAT."""

import dataclasses

import numpy as np
import pytest

from pipeline.geometry import points_in_polygon
from pipeline.pdm import LabelCol, build_context, collision, score
from pipeline.pdm.collision import FclNarrowphase, boxes_intersect
from pipeline.pdm.geometry import (
    _COLUMN_SLACK_M,
    PolygonGrid,
    PolygonSet,
    box_corners,
    boxes_distance,
    polygon_intersects_aabb,
)
from pipeline.pdm.kernels import partial_keys, precheck_pairs
from pipeline.pdm.metrics import Polyline
from pipeline.types import EgoSpec, PlainScene

# Exactly representable ego dimensions, for boundary-exact cases.
EXACT_EGO = EgoSpec(length_m=5.0, width_m=2.5, height_m=1.8, rear_axle_to_center_m=1.5, wheel_base_m=3.0)


def rect(x0, y0, x1, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def road(y_lo=-1.75, y_hi=5.25, split=1.75, x0=-50.0, x1=250.0, block=None):
    """A roadblock and two eastbound lanes split at ``split``, both on route."""
    return [("ROADBLOCK", "rb", rect(x0, y_lo, x1, y_hi) if block is None else block),
            ("LANE", "lane_r", rect(x0, y_lo, x1, split)), ("LANE", "lane_l", rect(x0, split, x1, y_hi))]


def agent(token, typ, x, y, vx=0.0, vy=0.0, yaw=0.0, length=4.5, width=2.0, frames=51):
    t = np.arange(frames) * 0.1
    st = np.zeros((frames, 7))
    st[:, 0], st[:, 1], st[:, 2] = x + vx * t, y + vy * t, yaw
    st[:, 3], st[:, 4], st[:, 5], st[:, 6] = length, width, vx, vy
    return token, typ, st


def make_scene(agents=(), polys=None, route=("lane_r", "lane_l"), ego_v=10.0, ego_ax=0.0, pad_agents=0):
    polys = road() if polys is None else polys
    agents = list(agents)
    n = len(agents) + pad_agents
    states = np.zeros((51, n, 7))
    valid = np.zeros((51, n), bool)
    tokens = np.array([a[0] for a in agents] + [""] * pad_agents, dtype="<U16")
    types = np.array([a[1] for a in agents] + [""] * pad_agents, dtype="<U16")
    for i, (_, _, st) in enumerate(agents):
        states[:, i] = st
        valid[:, i] = True
    states[:, len(agents):] = 3.0  # padding garbage (overlapping the ego) that must be ignored
    rings = [p[2] for p in polys]
    off = np.concatenate([[0], np.cumsum([len(r) for r in rings])])
    cl_x = np.linspace(-50, 250, 301)
    return PlainScene(
        ego=np.array([0.0, 0.0, 0.0, ego_v, 0.0, ego_ax, 0.0]), agent_tokens=tokens, agent_types=types,
        agent_states=states, agent_valid=valid, map_poly_xy=np.concatenate(rings), map_poly_offsets=off,
        map_poly_layer=np.array([p[0] for p in polys]), map_poly_id=np.array([p[1] for p in polys]),
        route_lane_ids=np.array(route), centerline=np.stack([cl_x, np.zeros_like(cl_x), np.zeros_like(cl_x)], -1))


def straight(v0, accel=0.0, y=0.0, n=8, dt=0.5):
    t = np.arange(1, n + 1) * dt
    if accel < 0:
        t_stop = v0 / -accel
        x = np.where(t < t_stop, v0 * t + 0.5 * accel * t**2, v0 * t_stop + 0.5 * accel * t_stop**2)
    else:
        x = v0 * t + 0.5 * accel * t**2
    return np.stack([x, np.full_like(t, y), np.zeros_like(t)], -1)[None]


def ref_straight(v):
    t = np.arange(1, 51) * 0.1
    return np.stack([v * t, np.zeros_like(t), np.zeros_like(t)], -1), t


def run(scene, cands, ego=None, mode="v1", ref_v=10.0, **kw):
    rp, rt = ref_straight(ref_v)
    ctx = build_context(scene, ego=ego or EgoSpec(), mode=mode, reference_poses=rp, reference_times_s=rt, **kw)
    return ctx, score(ctx, cands)


# ------------------------------------------------------------------------------------------------------------ NC


@pytest.mark.parametrize("typ,expected", [("vehicle", 0.0), ("traffic_cone", 0.5), ("generic_object", 0.5)])
def test_parked_object_vehicle_vs_static(typ, expected):
    scene = make_scene([agent("parked", typ, 25.0, 0.0)], pad_agents=2)
    _, lab = run(scene, straight(10.0))
    assert lab.nc[0] == expected
    assert lab.collision_agent[0] == 0 and np.isfinite(lab.collision_step[0])
    assert lab.pdms[0] == pytest.approx(0.0 if expected == 0 else 0.5 * lab.pdms[0] / 0.5)


def test_padding_agents_are_ignored():
    scene = make_scene([], pad_agents=3)
    _, lab = run(scene, straight(10.0))
    assert lab.nc[0] == 1.0 and lab.ttc[0] == 1.0 and lab.collision_agent[0] == -1


@pytest.mark.parametrize("agents", [[], [agent("lead", "vehicle", 30.0, 0.0, vx=5.0)]])
def test_builtin_reference_planner(agents):
    ctx = build_context(make_scene(agents))
    assert ctx.reference.source == "pdm_closed"
    ref = ctx.reference.labels
    assert ref["nc"] == 1.0 and ref["dac"] == 1.0 and ref["ttc"] == 1.0
    # Free road: full speed (15 m/s IDM target, 1.5 m/s^2 from 10 m/s); behind a 5 m/s car: it slows down.
    if agents:
        assert ctx.reference.raw_progress_m < 35.0
    else:
        assert ctx.reference.raw_progress_m > 40.0
    lab = score(ctx, straight(10.0))
    assert 0.0 <= lab.ep[0] <= 1.0


def test_rear_ended_by_faster_agent_not_at_fault():
    scene = make_scene([agent("chaser", "vehicle", -8.0, 0.0, vx=12.0)], ego_v=5.0)
    ctx, lab = run(scene, straight(5.0), ref_v=5.0)
    assert lab.nc[0] == 1.0 and not np.isfinite(lab.collision_step[0])
    # TTC is NAVSIM's, not NC's: the non-reactive chaser drives through the ego, and at the 0.9 s projection of
    # step 0 its centre is already ahead of the ego's rear axle, so TTC fails although NC does not.
    assert lab.ttc[0] == 0.0 and lab.ttc_step[0] == 0
    # Control: the same geometry with a slow agent ahead is at fault (ego's front hits a moving car).
    scene2 = make_scene([agent("lead", "vehicle", 12.0, 0.0, vx=1.0)], ego_v=5.0)
    _, lab2 = run(scene2, straight(5.0), ref_v=5.0)
    assert lab2.nc[0] == 0.0


def _side_agent(y_center):
    # Alongside the ego at the same speed, overlapping its left side by 0.1 m; short enough to miss the front edge.
    return agent("side", "vehicle", 1.461, y_center, vx=10.0, length=3.0, width=2.0)


def test_lateral_contact_inside_one_lane_not_at_fault():
    polys = road(y_lo=-2.0, y_hi=6.0, split=2.0)  # the ego box lies inside lane_r
    scene = make_scene([_side_agent(1.1485 + 0.9)], polys=polys)
    _, lab = run(scene, straight(10.0))
    assert lab.nc[0] == 1.0


def test_lateral_contact_straddling_two_lanes_at_fault():
    polys = road(y_lo=-3.5, y_hi=4.5, split=0.5)  # the lane split runs under the ego box
    scene = make_scene([_side_agent(1.1485 + 0.9)], polys=polys)
    _, lab = run(scene, straight(10.0))
    assert lab.nc[0] == 0.0 and lab.collision_step[0] == 0


# ----------------------------------------------------------------------------------------------------- DAC / DDC


def _notched_block(x0, x1, y_notch=1.0):
    return np.array([[-50, -1.75], [250, -1.75], [250, 5.25], [x1, 5.25], [x1, 1.75], [x1, y_notch], [x0, y_notch],
                     [x0, 1.75], [x0, 5.25], [-50, 5.25]], float)


def test_corner_off_road_for_one_step():
    # At 10 m/s the front-left corner sits at x = 4.049 + t m; only step 21 (x = 25.049) lies over the notch.
    polys = road(block=_notched_block(25.0, 25.1))
    _, lab = run(make_scene(polys=polys), straight(10.0))
    assert lab.dac[0] == 0.0 and lab.dac_step[0] == 21
    assert lab.pdms[0] == 0.0 and lab.ep[0] == 0.0  # v1: EP is masked by the multipliers
    # Control: the same notch between the corner samples is never hit.
    polys2 = road(block=_notched_block(25.5, 25.6))
    _, lab2 = run(make_scene(polys=polys2), straight(10.0))
    assert lab2.dac[0] == 1.0 and not np.isfinite(lab2.dac_step[0])


def test_corner_exactly_on_boundary_is_off_road():
    cand = np.zeros((1, 8, 3))  # stopped ego: the corners stay at y = +-1.25 exactly
    for y_hi, expected in ((1.25, 0.0), (1.2500001, 1.0)):
        polys = [("ROADBLOCK", "rb", rect(-50, -5, 250, y_hi)), ("LANE", "lane_r", rect(-50, -5, 250, y_hi))]
        _, lab = run(make_scene(polys=polys, route=("lane_r",), ego_v=0.0), cand, ego=EXACT_EGO, ref_v=0.0)
        assert lab.dac[0] == expected, y_hi


def test_strict_interior_point_in_polygon():
    ring = rect(0, 0, 2, 1)
    px = np.array([1.0, 0.0, 2.0, 1.0, 1.0, 0.5, 2.0 + 1e-12])
    py = np.array([0.5, 0.5, 1.0, 0.0, 1.0, 1e-12, 0.5])
    want = np.array([True, False, False, False, False, True, False])
    np.testing.assert_array_equal(points_in_polygon(np.stack([px, py], -1), ring), want)
    grid = PolygonGrid(PolygonSet.from_rings([ring]), [ring], cell_m=0.5)
    np.testing.assert_array_equal(grid.in_any(px, py, np.array([True])), want)


def test_grid_matches_brute_force_on_nonconvex_polygons():
    rng = np.random.default_rng(3)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 40))
    rad = rng.uniform(3, 10, 40)
    star = np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)
    rings = [star, rect(-2, -2, 2, 2) + 0.3, _notched_block(1.0, 2.0)[:, :] * 0.05]
    grid = PolygonGrid(PolygonSet.from_rings(rings), rings, cell_m=0.7)
    p = rng.uniform(-11, 11, (20000, 2))
    p[:200] = star[rng.integers(0, 40, 200)]  # vertices: on the boundary
    for m, ring in enumerate(rings):
        sub = np.zeros(len(rings), bool)
        sub[m] = True
        np.testing.assert_array_equal(grid.in_any(p[:, 0], p[:, 1], sub), points_in_polygon(p, ring))


def test_grid_edge_cells_equal_a_brute_force_box_test():
    """The cells an edge touches (enumerated per column) are exactly those of a segment-vs-square SAT over every
    cell of the edge's bounding box: on grid lines, near-vertical, horizontal, zero-length and long diagonal edges."""
    rng = np.random.default_rng(7)
    n = 600
    scale = 10.0 ** rng.integers(0, 3, (n, 1))  # many end points on grid lines
    a = np.round(rng.uniform(-25, 25, (n, 2)) * scale) / scale
    step = np.stack([rng.choice([0.0, 1e-13, 1e-10, 1e-7, 1e-3, 0.5, 3.0, 17.0], n) * rng.choice([-1, 1], n),
                     np.round(rng.uniform(-20, 20, n) * scale[:, 0]) / scale[:, 0]], -1)
    swap = rng.random(n) < 0.5
    step[swap] = step[swap][:, ::-1]
    b = a + step
    grid = PolygonGrid(PolygonSet.from_rings([rect(-30, -30, 30, 30)]), cell_m=0.5)
    # each segment its own one-edge "polygon": keys = cell * n + segment
    keys = partial_keys(a[:, 0].copy(), a[:, 1].copy(), b[:, 0].copy(), b[:, 1].copy(), np.arange(n + 1),
                        grid.x0, grid.y0, grid.cell_m, grid.nx, grid.ny, _COLUMN_SLACK_M)
    assert np.all(np.diff(keys) > 0)  # sorted, unique
    got = set(zip((keys % n).tolist(), (keys // n).tolist()))
    h, want = grid.cell_m, set()
    for i in range(n):
        lo = np.floor((np.minimum(a[i], b[i]) - [grid.x0, grid.y0] - 1e-9) / h).astype(int)
        hi = np.floor((np.maximum(a[i], b[i]) - [grid.x0, grid.y0] + 1e-9) / h).astype(int)
        lo, hi = np.maximum(lo, 0), np.minimum(hi, [grid.nx - 1, grid.ny - 1])
        iy, ix = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
        nrm = np.array([-(b[i, 1] - a[i, 1]), b[i, 0] - a[i, 0]])
        corners = np.stack([grid.x0 + (ix[..., None] + [0, 1, 0, 1]) * h - a[i, 0],
                            grid.y0 + (iy[..., None] + [0, 0, 1, 1]) * h - a[i, 1]], -1)
        proj = corners @ nrm
        tol = 1e-9 * (np.abs(nrm).sum() + 1.0)
        touch = (proj.min(-1) <= tol) & (proj.max(-1) >= -tol)
        want |= {(i, int(c)) for c in (iy * grid.nx + ix)[touch]}
    assert got == want


@pytest.mark.parametrize("gap,expected", [(3.0, 0.5), (7.0, 0.0), (1.0, 1.0)])
def test_oncoming_lane_driving_ddc(gap, expected):
    # The box centre (x = 1.461 + t m at 10 m/s) crosses an off-route lane piece of length ``gap``.
    polys = [("ROADBLOCK", "rb", rect(-50, -1.75, 250, 1.75)), ("LANE", "a", rect(-50, -1.75, 20, 1.75)),
             ("LANE", "b", rect(20, -1.75, 20 + gap, 1.75)), ("LANE", "c", rect(20 + gap, -1.75, 250, 1.75))]
    _, lab = run(make_scene(polys=polys, route=("a", "c")), straight(10.0))
    assert lab.ddc[0] == expected
    assert lab.pdms[0] > 0.9  # v1.1: DDC has weight 0


# ------------------------------------------------------------------------------------------------ TTC / C / EP


def test_stopped_ego_never_fails_ttc():
    oncoming = agent("oncoming", "vehicle", 15.0, 0.0, vx=-5.0, yaw=np.pi)
    _, lab = run(make_scene([oncoming], ego_v=0.0), np.zeros((1, 8, 3)), ref_v=0.0)
    assert lab.ttc[0] == 1.0 and lab.nc[0] == 1.0  # STOPPED_EGO contact, never at fault
    # Control: a slowly moving ego fails TTC against the same car.
    _, lab2 = run(make_scene([oncoming], ego_v=2.0), straight(2.0), ref_v=2.0)
    assert lab2.ttc[0] == 0.0


@pytest.mark.parametrize("accel,expected", [(-7.0, 0.0), (-2.0, 1.0), (0.0, 1.0)])
def test_harsh_brake_fails_comfort(accel, expected):
    _, lab = run(make_scene(), straight(10.0, accel))
    assert lab.c[0] == expected


def test_ep_of_slower_candidate_relative_to_reference():
    ctx, lab = run(make_scene(), np.concatenate([straight(10.0 * 0.5 / 0.5, -2.5), straight(10.0), straight(10, 1.0)]))
    ref = ctx.reference.masked_progress_m
    assert ref > 5.0
    np.testing.assert_allclose(lab.ep[0], lab.progress_raw_m[0] / ref, rtol=1e-12)
    assert 0.5 < lab.ep[0] < 0.9 and lab.progress_raw_m[0] < ref
    assert lab.ep[1] == pytest.approx(1.0, abs=2e-3)  # same as the reference
    assert lab.ep[2] == 1.0  # faster than the reference: pairwise max is itself


def test_touching_boxes_collide():
    c = np.array([[0.0, 0.0]] * 4)
    other = np.array([[4.0, 0.0], [4.0, 2.0], [4.0 + 1e-9, 0.0], [4.0 - 1e-9, 0.0]])
    got = boxes_intersect(c, np.zeros(4), 2.0, 1.0, other, np.zeros(4), 2.0, 1.0)
    np.testing.assert_array_equal(got, [True, True, False, True])  # shared edge, shared corner, gap, overlap
    # In a scene: a parked car exactly touching the ego's left side at t0 is an at-fault contact at step 0.
    for dy, expected in ((0.0, 0.0), (1e-5, 1.0)):
        parked = agent("parked", "vehicle", 1.5, 2.25 + dy, length=4.0, width=2.0)
        _, lab = run(make_scene([parked], ego_v=10.0), straight(10.0), ego=EXACT_EGO)
        assert lab.nc[0] == expected, dy


# ------------------------------------------------------------------------------------------------------- v2 mode


def test_v2_lane_keeping_and_epdms():
    # A candidate that changes into the parallel lane stays > 0.5 m off the route centerline for > 2 s: LK 0.
    t = np.arange(1, 9) * 0.5
    change = np.stack([10 * t, np.clip(t, 0, 1) * 3.5, np.zeros_like(t)], -1)[None]
    ctx, lab = run(make_scene(), np.concatenate([straight(10.0), change]), mode="v2")
    assert ctx.ttc_steps == 32
    np.testing.assert_array_equal(lab.lk, [1.0, 0.0])
    np.testing.assert_array_equal(lab.tlc, [1.0, 1.0])
    m = lab.matrix(np.float64)
    want = lab.nc * lab.dac * lab.ddc * lab.tlc * (5 * lab.ep + 5 * lab.ttc + 2 * lab.lk + 2 * lab.hc) / 14
    np.testing.assert_allclose(m[:, LabelCol.PDMS], want)
    np.testing.assert_allclose(lab.epdms, want)


def test_dense_sampling_equals_sparse_for_linear_motion():
    t = np.arange(1, 41) * 0.1
    dense = np.stack([10 * t, np.zeros_like(t), np.zeros_like(t)], -1)[None]
    ctx, sparse = run(make_scene([agent("parked", "vehicle", 25.0, 0.0)]), straight(10.0))
    d = score(ctx, dense, dt_s=0.1)
    for k in ("nc", "dac", "ttc", "c", "collision_step", "ttc_step"):
        assert getattr(d, k)[0] == getattr(sparse, k)[0], k
    assert d.progress_raw_m[0] == pytest.approx(sparse.progress_raw_m[0], abs=1e-9)


# -------------------------------------------------------------------------------------------------- FCL vs SAT


def _sat_overlap(c1, y1, hl1, hw1, c2, y2, hl2, hw2):
    """Independent 2-D separating-axis test on the four box axes; touching counts as overlap."""
    b1 = box_corners(c1, y1, hl1, hw1)
    b2 = box_corners(c2, y2, hl2, hw2)
    axes = np.stack([np.stack([np.cos(y1), np.sin(y1)], -1), np.stack([-np.sin(y1), np.cos(y1)], -1),
                     np.stack([np.cos(y2), np.sin(y2)], -1), np.stack([-np.sin(y2), np.cos(y2)], -1)], 1)
    p1 = np.einsum("pad,pcd->pac", axes, b1)
    p2 = np.einsum("pad,pcd->pac", axes, b2)
    sep = (p1.max(-1) < p2.min(-1)) | (p2.max(-1) < p1.min(-1))
    return ~sep.any(1)


def _random_box_pairs(rng: np.random.Generator, n: int, reach_m: float) -> tuple[np.ndarray, ...]:
    """n random box pairs (centre, heading, half length, half width of each) with centres within +-reach_m."""
    c1, c2 = rng.uniform(-reach_m, reach_m, (n, 2)), rng.uniform(-reach_m, reach_m, (n, 2))
    y1, y2 = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    hl1, hl2 = rng.uniform(0.2, 3.0, n), rng.uniform(0.2, 3.0, n)
    hw1, hw2 = rng.uniform(0.2, 1.5, n), rng.uniform(0.2, 1.5, n)
    return c1, y1, hl1, hw1, c2, y2, hl2, hw2


def test_fcl_agrees_with_sat_on_random_pairs():
    c1, y1, hl1, hw1, c2, y2, hl2, hw2 = _random_box_pairs(np.random.default_rng(7), 10_000, 3.0)
    want = _sat_overlap(c1, y1, hl1, hw1, c2, y2, hl2, hw2)
    raw = FclNarrowphase().collide(c1, y1, 2 * hl1, 2 * hw1, c2, y2, 2 * hl2, 2 * hw2)
    np.testing.assert_array_equal(raw, want)
    staged = boxes_intersect(c1, y1, hl1, hw1, c2, y2, hl2, hw2)
    np.testing.assert_array_equal(staged, want)
    assert 0.2 < want.mean() < 0.8  # both outcomes well represented


def test_quick_rejection_never_changes_the_box_verdict():
    """The trigonometry-free rejection the contact search uses decides only pairs the full test calls MISS: on
    random and near-touching pairs (gaps of 0 .. 1e-5 m along a box axis) both give the same HIT / MISS / UNDECIDED,
    and every MISS of the quick test is a true miss."""
    rng = np.random.default_rng(11)
    n = 20_000
    hl1, hw1 = rng.uniform(0.2, 3.0, n), rng.uniform(0.2, 1.5, n)
    hl2, hw2 = rng.uniform(0.2, 3.0, n), rng.uniform(0.2, 1.5, n)
    y1 = rng.uniform(-50.0, 50.0, n)
    y2 = np.where(rng.random(n) < 0.3, y1 + rng.choice([0.0, np.pi / 2, np.pi], n), rng.uniform(-50.0, 50.0, n))
    c1 = rng.uniform(-20, 20, (n, 2))
    # the second box along the first's heading at touching distance (when aligned) plus a tiny gap, or anywhere
    gap = rng.choice([0.0, 1e-9, 1e-7, 1.05e-6, 1e-5], n)
    along = np.stack([np.cos(y1), np.sin(y1)], -1) * (hl1 + hl2 + gap)[:, None]
    c2 = np.where((rng.random(n) < 0.5)[:, None], c1 + along, c1 + rng.uniform(-8, 8, (n, 2)))
    args = (c1[:, 0].copy(), c1[:, 1].copy(), y1, np.cos(y1), np.sin(y1), hl1, hw1, c2[:, 0].copy(), c2[:, 1].copy(),
            y2, np.cos(y2), np.sin(y2), hl2, hw2, collision._MARGIN_M, collision._QUICK_TOL_M, collision._DEEP_M)
    full, quick = precheck_pairs(*args, False), precheck_pairs(*args, True)
    np.testing.assert_array_equal(quick, full)
    assert {1, 2}.issubset(set(full.tolist()))
    miss = quick == 2
    assert not _sat_overlap(c1[miss], y1[miss], hl1[miss], hw1[miss], c2[miss], y2[miss], hl2[miss], hw2[miss]).any()


def test_box_distance_is_zero_on_overlap_and_the_boundary_gap_otherwise():
    """PDM-Closed's leading-object distances: 0 exactly when the boxes meet (the independent SAT), otherwise the gap
    between the two outlines (densely sampled boundary points give it to within the sampling step)."""
    c1, y1, hl1, hw1, c2, y2, hl2, hw2 = _random_box_pairs(np.random.default_rng(5), 300, 4.0)
    d = boxes_distance(c1, y1, hl1, hw1, c2, y2, hl2, hw2)
    overlap = _sat_overlap(c1, y1, hl1, hw1, c2, y2, hl2, hw2)
    np.testing.assert_array_equal(d == 0.0, overlap)
    u = np.linspace(0.0, 1.0, 400)

    def outline(c, y, hl, hw):
        k = box_corners(c, y, hl, hw)
        return np.concatenate([k[i] + u[:, None] * (k[(i + 1) % 4] - k[i]) for i in range(4)])

    for i in np.flatnonzero(~overlap)[:60]:
        a, b = outline(c1[i], y1[i], hl1[i], hw1[i]), outline(c2[i], y2[i], hl2[i], hw2[i])
        brute = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min()
        assert d[i] <= brute + 1e-12 and brute - d[i] < 0.02, (i, d[i], brute)


def test_polyline_projection_equals_a_full_scan():
    """Progress and distances along the centerline: the pruned search returns the first segment at the minimum
    distance, as a scan of every segment does -- on a wiggly line, a line doubling back on itself (ties between
    far-apart segments) and points on vertices."""
    rng = np.random.default_rng(3)
    t = np.linspace(0, 60, 301)
    lines = [np.stack([t, 3 * np.sin(t / 4)], -1),
             np.concatenate([np.stack([t, np.zeros_like(t)], -1), np.stack([t[::-1], np.full_like(t, 4.0)], -1)])]
    for xy in lines:
        line = Polyline(xy)
        tie = np.stack([t, np.full_like(t, 2.0)], -1)  # equidistant from both halves of the doubled line
        p = np.concatenate([rng.uniform([-5, -6], [65, 10], (2000, 2)), xy[::7], tie])
        a, seg = xy[:-1], np.diff(xy, axis=0)
        f = np.clip(((p[:, None] - a[None]) * seg[None]).sum(-1) / (seg**2).sum(-1)[None], 0.0, 1.0)
        d2 = ((p[:, None] - (a[None] + f[..., None] * seg[None])) ** 2).sum(-1)
        j = np.argmin(d2, axis=1)  # first minimum
        seg_len = np.sqrt((seg**2).sum(-1))
        s_full = np.concatenate([[0.0], np.cumsum(seg_len)])[j] + f[np.arange(len(p)), j] * seg_len[j]
        np.testing.assert_array_equal(line.distance(p), np.sqrt(d2[np.arange(len(p)), j]))
        np.testing.assert_allclose(line.project(p), s_full, rtol=0, atol=1e-9)


def test_map_square_selection_predicate():
    """The map selection's polygon-vs-square test (touching counts): a polygon crossing the square with no vertex
    in it, one holding the whole square, touching at a corner or along a side, and missing by 1e-9 m."""
    sq = (-10.0, -10.0, 10.0, 10.0)
    cases = [
        (rect(-50, -1, 50, 1), True),  # a long lane through the square, no vertex inside
        (rect(-50, -50, 50, 50), True),  # holds the square
        (rect(10, 10, 20, 20), True),  # touches at a corner
        (rect(10, -5, 20, 5), True),  # touches along a side
        (rect(10 + 1e-9, -5, 20, 5), False),
        (np.array([[-30.0, 0.0], [0.0, -30.0], [30.0, 0.0], [0.0, 30.0]]), True),  # diamond holding the square
        (np.array([[5.0, 30.0], [30.0, 5.0], [30.0, 30.0]]), False),  # beside it, bounding boxes overlap
    ]
    for ring, want in cases:
        assert polygon_intersects_aabb(ring, *sq) is want, ring


def test_bad_inputs_give_clear_errors():
    ctx, _ = run(make_scene(), straight(10.0))
    assert len(score(ctx, np.zeros((0, 8, 3)))) == 0
    with pytest.raises(ValueError, match="candidates"):
        score(ctx, np.zeros((4, 8, 2)))
    scene = make_scene([agent("x", "spaceship", 30.0, 0.0)])
    with pytest.raises(ValueError, match="unknown object types"):
        build_context(scene, source="my_scene.npz")
    one = make_scene()
    one = PlainScene(**{**one.to_arrays(), "centerline": np.zeros((1, 3))})
    with pytest.raises(ValueError, match="my_scene.npz: 'centerline'"):
        build_context(one, source="my_scene.npz")


# ------------------------------------------------------------------------------------------------------------ TLC


@pytest.mark.parametrize("red_from_s,v,expected", [(0.0, 10.0, 0.0), (0.0, 2.0, 1.0), (3.0, 10.0, 0.0),
                                                  (None, 10.0, 1.0)])
def test_traffic_light_compliance_v2(red_from_s, v, expected):
    """TLC (v2): the ego box meets an on-route lane connector at a step where its light is red (every step 0..40
    counts, so a light that turns red while the ego is inside fails too); too slow to reach it, or no red light,
    passes."""
    polys = road() + [("LANE_CONNECTOR", "lc_red", rect(25.0, -1.75, 35.0, 1.75))]
    scene = make_scene(polys=polys, route=("lane_r", "lane_l", "lc_red"), ego_v=v)
    on = np.zeros((51, 1), bool)
    if red_from_s is not None:
        on[int(round(red_from_s * 10)):] = True
    scene = dataclasses.replace(scene, red_light_ids=np.array(["lc_red"]), red_light_on=on)
    _, lab = run(scene, straight(v), mode="v2", ref_v=v)
    assert lab.tlc[0] == expected
    if expected == 0.0:
        assert lab.pdms[0] == 0.0  # TLC is a multiplier
    _, lab1 = run(scene, straight(v), mode="v1", ref_v=v)
    assert np.isnan(lab1.tlc[0])  # v1 has no TLC


def test_red_light_ids_must_name_a_lane_connector():
    scene = make_scene()
    scene = dataclasses.replace(scene, red_light_ids=np.array(["nope"]), red_light_on=np.ones((51, 1), bool))
    with pytest.raises(ValueError, match="'red_light_ids' \\['nope'\\] name no LANE_CONNECTOR polygon"):
        build_context(scene, mode="v2")
