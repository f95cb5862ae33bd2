"""Procedural road maps for synthetic logs: multi-lane straight and curved roads and 4-way intersections.

Maps are built in a local metric frame (right-hand traffic) as long internal lanes that the traffic simulation drives
on; :func:`to_map_data` exports them to :class:`pipeline.types.MapData` in the log's map frame, splitting long lanes
into segments of about ``segment_m`` with predecessors, successors and same-direction neighbours.

Road layout across the reference line (left normal ``n``): forward lanes ``0..n_fwd-1`` lie at offsets
``-(i + 0.5) * lane_w`` (driving along the reference), backward lanes at ``+(j + 0.5) * lane_w`` (driving against it),
and optional parking lanes sit outside the outermost lane on either side.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry import polyline_arclength, polyline_headings
from pipeline.types import Lane, MapData, MapPolygon

BEZIER_CIRCLE_K = 0.5523  # cubic Bezier handle length (fraction of the corner distance) that best fits a quarter circle


# ----------------------------------------------------------------------------------------------------- polylines


def polyline_normals(xy: np.ndarray) -> np.ndarray:
    """(N, 2) polyline -> (N, 2) unit left normals, averaged at interior vertices so offsets stay smooth."""
    d = np.diff(xy, axis=0)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    t = np.concatenate([d[:1], d[:-1] + d[1:], d[-1:]], axis=0)
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def offset_polyline(xy: np.ndarray, offset_m: float) -> np.ndarray:
    """Shift a polyline by ``offset_m`` along its left normal (negative = to the right)."""
    return xy + offset_m * polyline_normals(xy)


def resample_polyline(xy: np.ndarray, ds_m: float, tags: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """Resample (N, 2) at uniform arclength ``ds_m``; ``tags`` (N,) per vertex follow the segment they start."""
    s = polyline_arclength(xy)
    keep = np.concatenate([[True], np.diff(s) > 1e-9])
    xy, s = xy[keep], s[keep]
    tags = tags[keep] if tags is not None else None
    n = max(2, int(np.floor(s[-1] / ds_m)) + 1)
    s_new = np.arange(n) * ds_m
    s_new[-1] = min(s_new[-1], s[-1])
    out = np.stack([np.interp(s_new, s, xy[:, 0]), np.interp(s_new, s, xy[:, 1])], axis=1)
    if tags is None:
        return out, None
    seg = np.clip(np.searchsorted(s, s_new, side="right") - 1, 0, len(s) - 1)
    return out, tags[seg]


def straight_ref(p0_xy: np.ndarray, yaw_rad: float, length_m: float, ds_m: float = 10.0) -> np.ndarray:
    n = max(2, int(np.ceil(length_m / ds_m)) + 1)
    t = np.linspace(0.0, length_m, n)
    return np.asarray(p0_xy, float)[None] + t[:, None] * np.array([np.cos(yaw_rad), np.sin(yaw_rad)])[None]


def arc_ref(p0_xy: np.ndarray, yaw0_rad: float, radius_m: float, angle_rad: float, ds_m: float = 2.0) -> np.ndarray:
    """Circular arc starting at ``p0`` with heading ``yaw0``; positive ``angle_rad`` turns left."""
    sign = np.sign(angle_rad) or 1.0
    centre = np.asarray(p0_xy, float) + sign * radius_m * np.array([-np.sin(yaw0_rad), np.cos(yaw0_rad)])
    n = max(3, int(np.ceil(abs(angle_rad) * radius_m / ds_m)) + 1)
    phi = yaw0_rad - sign * np.pi / 2 + np.linspace(0.0, angle_rad, n)
    return centre[None] + radius_m * np.stack([np.cos(phi), np.sin(phi)], axis=1)


def bezier_connector(p0_xy: np.ndarray, yaw0_rad: float, p1_xy: np.ndarray, yaw1_rad: float,
                     n: int = 40) -> np.ndarray:
    """Smooth (n, 2) curve from pose 0 to pose 1 (cubic Bezier; near-circular for a 90-degree corner)."""
    d0 = np.array([np.cos(yaw0_rad), np.sin(yaw0_rad)])
    d1 = np.array([np.cos(yaw1_rad), np.sin(yaw1_rad)])
    chord = float(np.linalg.norm(p1_xy - p0_xy))
    a_mat = np.stack([d0, d1], axis=1)
    if abs(np.linalg.det(a_mat)) < 1e-3:  # (anti)parallel headings: straight-ish S-curve
        h0 = h1 = chord / 3.0
    else:  # corner point where the two heading lines meet: p0 + a d0 = p1 - b d1
        a, b = np.linalg.solve(a_mat, p1_xy - p0_xy)
        h0, h1 = BEZIER_CIRCLE_K * abs(a), BEZIER_CIRCLE_K * abs(b)
    c0, c1, c2, c3 = p0_xy, p0_xy + h0 * d0, p1_xy - h1 * d1, p1_xy
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * c0 + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t**2 * c2 + t**3 * c3


# ----------------------------------------------------------------------------------------------------- map model


@dataclass
class LanePath:
    """A long internal lane in the local frame (exported in segments). Polylines are ordered along travel."""

    lane_id: str
    center: np.ndarray
    left: np.ndarray
    right: np.ndarray
    road: str = ""
    index: int = 0  # lane index counted from the median (0 = innermost)
    is_intersection: bool = False
    movement: str = ""  # connectors: "left" | "right" | "straight"
    successors: list[str] = field(default_factory=list)
    predecessors: list[str] = field(default_factory=list)
    left_neighbor: str = ""
    right_neighbor: str = ""
    left_mark: str = ""
    right_mark: str = ""
    split_idx: tuple[int, ...] = ()  # vertex indices where exported segments start (besides 0)


@dataclass
class Crosswalk:
    """A rectangular crossing: ``across`` is the unit direction pedestrians walk (across the road)."""

    poly_id: str
    center: np.ndarray
    across: np.ndarray
    half_across_m: float  # half the road width to cross (kerb to kerb)
    half_width_m: float  # half the stripe width along the road

    def polygon(self) -> np.ndarray:
        along = np.array([-self.across[1], self.across[0]])
        a, w = self.half_across_m * self.across, self.half_width_m * along
        return np.stack([self.center - a - w, self.center + a - w, self.center + a + w, self.center - a + w])


@dataclass
class ParkingStrip:
    """A parking lane: centreline ordered along the adjacent traffic direction, stations where parking is barred."""

    center: np.ndarray
    barred_s: list[tuple[float, float]] = field(default_factory=list)


@dataclass
class SynthMap:
    kind: str
    lanes: dict[str, LanePath]
    drivable: list[MapPolygon]
    crosswalks: list[Crosswalk]
    parking: list[ParkingStrip]
    lane_w_m: float
    junction_half_m: float = 0.0  # half size of the square junction box (intersection maps)
    connectors: list[str] = field(default_factory=list)
    conflicts: dict[str, set[str]] = field(default_factory=dict)
    road_lanes: dict[str, list[str]] = field(default_factory=dict)  # road/direction key -> lane ids by index


def _strip_polygons(left_edge: np.ndarray, right_edge: np.ndarray, chunk: int, prefix: str,
                    layer: str = "ROADBLOCK") -> list[MapPolygon]:
    """Split a road band between two edges (same vertex count) into simple quadrilateral-strip polygons."""
    out = []
    n = len(left_edge)
    starts = list(range(0, n - 1, chunk))
    for k, a in enumerate(starts):
        b = min(a + chunk, n - 1)
        ring = np.concatenate([left_edge[a:b + 1], right_edge[a:b + 1][::-1]], axis=0)
        out.append(MapPolygon(poly_id=f"{prefix}_{k}", xy=ring, layer=layer))
    return out


def _split_indices(ref: np.ndarray, segment_m: float) -> tuple[int, ...]:
    s = polyline_arclength(ref)
    idx = []
    next_s = segment_m
    for i in range(1, len(s) - 1):
        if s[i] >= next_s - 1e-6:
            idx.append(i)
            next_s = s[i] + segment_m
    return tuple(idx)


def build_road(sm: SynthMap, road_id: str, ref: np.ndarray, n_fwd: int, n_bwd: int, *, parking_fwd: bool,
               parking_bwd: bool, parking_w_m: float = 2.5, segment_m: float = 50.0, chunk: int = 10) -> None:
    """Add the lanes, drivable strips and parking strips of one two-way road along reference ``ref`` (N, 2)."""
    w = sm.lane_w_m
    split = _split_indices(ref, segment_m)
    n_ref = len(ref)
    split_rev = tuple(sorted(n_ref - 1 - i for i in split))
    for direction, n_lanes, sign in (("f", n_fwd, -1.0), ("b", n_bwd, 1.0)):
        ids = [f"{road_id}_{direction}{i}" for i in range(n_lanes)]
        sm.road_lanes[f"{road_id}_{direction}"] = ids
        for i in range(n_lanes):
            inner = offset_polyline(ref, sign * i * w)
            outer = offset_polyline(ref, sign * (i + 1) * w)
            centre = offset_polyline(ref, sign * (i + 0.5) * w)
            if direction == "b":
                inner, outer, centre = inner[::-1], outer[::-1], centre[::-1]
            median_mark = "DOUBLE_SOLID_YELLOW" if (n_fwd and n_bwd) else "SOLID_WHITE"
            sm.lanes[ids[i]] = LanePath(
                lane_id=ids[i], center=centre, left=inner, right=outer, road=road_id, index=i,
                left_neighbor=ids[i - 1] if i > 0 else "", right_neighbor=ids[i + 1] if i + 1 < n_lanes else "",
                left_mark=median_mark if i == 0 else "DASHED_WHITE",
                right_mark="SOLID_WHITE" if i == n_lanes - 1 else "DASHED_WHITE",
                split_idx=split if direction == "f" else split_rev)
    right_w = n_fwd * w + (parking_w_m if parking_fwd else 0.0)
    left_w = n_bwd * w + (parking_w_m if parking_bwd else 0.0)
    sm.drivable += _strip_polygons(offset_polyline(ref, left_w), offset_polyline(ref, -right_w), chunk, f"rb_{road_id}")
    if parking_fwd:
        sm.parking.append(ParkingStrip(center=offset_polyline(ref, -(n_fwd * w + parking_w_m / 2))))
    if parking_bwd:
        sm.parking.append(ParkingStrip(center=offset_polyline(ref, n_bwd * w + parking_w_m / 2)[::-1]))


def road_half_widths(n_fwd: int, n_bwd: int, lane_w: float, park_f: bool, park_b: bool, park_w: float = 2.5
                     ) -> tuple[float, float]:
    """(right, left) extents of a road from its reference line, metres."""
    return n_fwd * lane_w + park_w * park_f, n_bwd * lane_w + park_w * park_b


def _add_crosswalk(sm: SynthMap, cid: str, center: np.ndarray, across: np.ndarray, half_across: float,
                   half_width: float = 1.5) -> Crosswalk:
    cw = Crosswalk(poly_id=cid, center=np.asarray(center, float), across=np.asarray(across, float) /
                   np.linalg.norm(across), half_across_m=half_across, half_width_m=half_width)
    sm.crosswalks.append(cw)
    return cw


def build_straight_map(rng: np.random.Generator, *, length_m: float = 500.0, start_m: float = -150.0,
                       midblock_crosswalk_s: float | None = None) -> SynthMap:
    """Two-way straight road along +x from ``start_m``; 1-3 lanes per direction, parking on some sides."""
    n_fwd = int(rng.integers(2, 4))
    n_bwd = int(rng.integers(1, 3))
    lane_w = float(rng.uniform(3.3, 3.8))
    park_f, park_b = bool(rng.random() < 0.7), bool(rng.random() < 0.5)
    sm = SynthMap(kind="straight", lanes={}, drivable=[], crosswalks=[], parking=[], lane_w_m=lane_w)
    ref = straight_ref(np.array([start_m, 0.0]), 0.0, length_m)
    build_road(sm, "r0", ref, n_fwd, n_bwd, parking_fwd=park_f, parking_bwd=park_b, chunk=5)
    if midblock_crosswalk_s is not None:
        rw, lw = road_half_widths(n_fwd, n_bwd, lane_w, park_f, park_b)
        x = midblock_crosswalk_s
        _add_crosswalk(sm, "cw_mid", np.array([x, (lw - rw) / 2]), np.array([0.0, 1.0]), (lw + rw) / 2)
        for p in sm.parking:
            p.barred_s.append((x - start_m - 10.0, x - start_m + 10.0) if p.center[0, 0] < p.center[-1, 0]
                              else (start_m + length_m - x - 10.0, start_m + length_m - x + 10.0))
    return sm


def build_curve_map(rng: np.random.Generator) -> SynthMap:
    """A two-way road: 120 m straight, an arc (radius 45-150 m, 45-110 degrees, left or right), 300 m straight."""
    n_fwd = int(rng.integers(1, 3))
    n_bwd = int(rng.integers(1, 3))
    lane_w = float(rng.uniform(3.4, 3.8))
    radius = float(rng.uniform(45.0, 150.0))
    angle = float(rng.uniform(np.deg2rad(45), np.deg2rad(110))) * (1 if rng.random() < 0.5 else -1)
    park_f = bool(rng.random() < 0.4)
    sm = SynthMap(kind="curve", lanes={}, drivable=[], crosswalks=[], parking=[], lane_w_m=lane_w)
    a = straight_ref(np.array([-120.0, 0.0]), 0.0, 120.0)
    b = arc_ref(a[-1], 0.0, radius, angle)
    c = straight_ref(b[-1], angle, 300.0)
    ref = np.concatenate([a, b[1:], c[1:]], axis=0)
    build_road(sm, "r0", ref, n_fwd, n_bwd, parking_fwd=park_f, parking_bwd=False, chunk=8)
    return sm


def _rot(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw), np.sin(yaw)])


def build_intersection_map(rng: np.random.Generator, *, arm_length_m: float = 260.0) -> SynthMap:
    """A 4-way junction at the origin. Arms 0..3 point east, north, west, south (outward = their forward lanes).

    Incoming lanes get turn lanes: with 3 lanes the inner one is left-only; the inner lane also turns left, the
    outer one also turns right. Connector lanes (``is_intersection``) link every allowed movement; ``conflicts``
    lists the connectors whose paths come within 3 m of each other (crossing or merging).
    """
    lane_w = float(rng.uniform(3.3, 3.7))
    n_main = int(rng.integers(1, 4))
    n_cross = int(rng.integers(1, 3))
    lanes_of_arm = [n_main, n_cross, n_main, n_cross]
    park = [bool(rng.random() < 0.5) for _ in range(4)]
    half_w = [max(road_half_widths(n, n, lane_w, p, p)) for n, p in zip(lanes_of_arm, park)]
    d0 = float(max(half_w) + rng.uniform(2.0, 4.0))
    sm = SynthMap(kind="intersection", lanes={}, drivable=[], crosswalks=[], parking=[], lane_w_m=lane_w,
                  junction_half_m=d0)
    for k in range(4):
        yaw = k * np.pi / 2
        ref = straight_ref(d0 * _rot(yaw), yaw, arm_length_m)
        build_road(sm, f"a{k}", ref, lanes_of_arm[k], lanes_of_arm[k], parking_fwd=park[k], parking_bwd=park[k],
                   chunk=5)
        # crosswalk across the arm just outside the junction; no parking near the junction
        rw, lw = road_half_widths(lanes_of_arm[k], lanes_of_arm[k], lane_w, park[k], park[k])
        centre = (d0 + 3.5) * _rot(yaw)
        _add_crosswalk(sm, f"cw_a{k}", centre, _rot(yaw + np.pi / 2), (rw + lw) / 2)
    for p in sm.parking:
        p.barred_s.append((0.0, 18.0))
        p.barred_s.append((arm_length_m - 18.0, arm_length_m))
    box = np.array([[d0, d0], [-d0, d0], [-d0, -d0], [d0, -d0]])
    sm.drivable.append(MapPolygon(poly_id="junction_0", xy=box, layer="INTERSECTION"))
    # connectors: incoming lanes are the backward lanes of each arm (they end at the junction edge)
    for a in range(4):
        n_in = lanes_of_arm[a]
        for j in range(n_in):
            src = sm.lanes[f"a{a}_b{j}"]
            moves = []
            if j == 0:
                moves.append("left")
            if not (n_in == 3 and j == 0):
                moves.append("straight")
            if j == n_in - 1:
                moves.append("right")
            for mv in moves:
                b = {"straight": (a + 2) % 4, "left": (a + 3) % 4, "right": (a + 1) % 4}[mv]
                n_out = lanes_of_arm[b]
                i = {"straight": min(j, n_out - 1), "left": 0, "right": n_out - 1}[mv]
                dst = sm.lanes[f"a{b}_f{i}"]
                cid = f"j_a{a}b{j}_a{b}f{i}"
                p0, p1 = src.center[-1], dst.center[0]
                yaw0 = float(polyline_headings(src.center)[-1])
                yaw1 = float(polyline_headings(dst.center[:2])[0])
                centre = bezier_connector(p0, yaw0, p1, yaw1, n=24 if mv == "straight" else 32)
                sm.lanes[cid] = LanePath(
                    lane_id=cid, center=centre, left=offset_polyline(centre, lane_w / 2),
                    right=offset_polyline(centre, -lane_w / 2), road="junction", is_intersection=True, movement=mv,
                    predecessors=[src.lane_id], successors=[dst.lane_id], left_mark="NONE", right_mark="NONE")
                src.successors.append(cid)
                dst.predecessors.append(cid)
                sm.connectors.append(cid)
    _compute_conflicts(sm)
    return sm


def _compute_conflicts(sm: SynthMap, clearance_m: float = 3.0) -> None:
    ids = sm.connectors
    pts = [resample_polyline(sm.lanes[c].center, 0.5)[0] for c in ids]
    sm.conflicts = {c: set() for c in ids}
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            la, lb = sm.lanes[ids[a]], sm.lanes[ids[b]]
            if la.predecessors == lb.predecessors:
                continue  # same entry lane: car-following handles it
            d = np.linalg.norm(pts[a][:, None, :] - pts[b][None, :, :], axis=-1)
            if d.min() < clearance_m:
                sm.conflicts[ids[a]].add(ids[b])
                sm.conflicts[ids[b]].add(ids[a])


# ----------------------------------------------------------------------------------------------------- export


def transform_xy(xy: np.ndarray, world_from_local_xyyaw: np.ndarray) -> np.ndarray:
    """(..., 2) local points -> map frame given the local frame's pose ``(x, y, yaw)`` in the map."""
    c, s = np.cos(world_from_local_xyyaw[2]), np.sin(world_from_local_xyyaw[2])
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y + world_from_local_xyyaw[0], s * x + c * y + world_from_local_xyyaw[1]], axis=-1)


def _segments(lp: LanePath) -> list[tuple[int, int]]:
    cuts = [0, *lp.split_idx, len(lp.center) - 1]
    return [(cuts[k], cuts[k + 1]) for k in range(len(cuts) - 1)]


def segment_ids(lp: LanePath) -> list[str]:
    """Exported lane ids of an internal lane (connectors keep their id)."""
    segs = _segments(lp)
    return [lp.lane_id] if len(segs) == 1 else [f"{lp.lane_id}_s{k}" for k in range(len(segs))]


def to_map_data(sm: SynthMap, world_from_local_xyyaw: np.ndarray) -> MapData:
    """Export to :class:`MapData` in the map frame (lanes split into segments with connectivity)."""
    tf = world_from_local_xyyaw
    lanes: list[Lane] = []
    for lp in sm.lanes.values():
        segs = _segments(lp)
        ids = segment_ids(lp)
        for k, (a, b) in enumerate(segs):
            preds = tuple(segment_ids(sm.lanes[p])[-1] for p in lp.predecessors) if k == 0 else (ids[k - 1],)
            succs = tuple(segment_ids(sm.lanes[s])[0] for s in lp.successors) if k == len(segs) - 1 else (ids[k + 1],)

            def nb(other: str, k: int = k) -> str:
                if not other:
                    return ""
                o_ids = segment_ids(sm.lanes[other])
                return o_ids[k] if k < len(o_ids) else ""

            lanes.append(Lane(
                lane_id=ids[k], left_xy=transform_xy(lp.left[a:b + 1], tf),
                right_xy=transform_xy(lp.right[a:b + 1], tf),
                center_xy=transform_xy(lp.center[a:b + 1], tf), is_intersection=lp.is_intersection,
                predecessors=preds, successors=succs, left_neighbor=nb(lp.left_neighbor),
                right_neighbor=nb(lp.right_neighbor), lane_type="VEHICLE", left_mark=lp.left_mark,
                right_mark=lp.right_mark))
    drivable = tuple(MapPolygon(poly_id=p.poly_id, xy=transform_xy(p.xy, tf), layer=p.layer) for p in sm.drivable)
    crosswalks = tuple(MapPolygon(poly_id=c.poly_id, xy=transform_xy(c.polygon(), tf), layer="CROSSWALK")
                       for c in sm.crosswalks)
    return MapData(drivable=drivable, lanes=tuple(lanes), crosswalks=crosswalks)
