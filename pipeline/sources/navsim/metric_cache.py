"""What NAVSIM v1.1's metric caching derives from the map for one scene: the corrected route, the Dijkstra
centerline, the on-route lanes, the starting lane's speed limit and the red on-route lane connectors.

NAVSIM computes these inside PDM-Closed's ``initialize`` / first iteration (``navsim/planning/simulation/planner/
pdm_planner/abstract_pdm_planner.py``, ``utils/route_utils.py``, ``utils/graph_search/{bfs_roadblock,dijkstra}.py``);
``../shared/docs/pdm_labels.md`` §1.4 summarises them. This module re-implements the same rules on our own map objects
(:class:`~pipeline.sources.navsim.nuplan_map.NuPlanMapData`), with the same search orders and tie-breaks:

1. route roadblocks = the initial frame's ``roadblock_ids``, de-duplicated in order;
2. route correction: the starting roadblock is the best candidate within 1 m of the rear axle whose interior lane has
   its nearest baseline point within 3 m and pi/4 of the ego (on-route first); if it is off-route, a backward BFS
   (depth 15) from the first route roadblock, else a forward BFS (depth 30) to one of the first three, splices it in;
   consecutive roadblocks that are not linked get the BFS path between them inserted; a route that loops back over an
   earlier roadblock connector (overlap > 1 m²) is cut there;
3. on-route lanes = the interior lanes and lane connectors of the corrected route roadblocks;
4. starting lane: among on-route lanes whose polygon contains the rear axle, the smallest heading error at the
   nearest baseline point; otherwise the lane containing the box centre or, failing that, the nearest to the footprint;
5. centerline = the concatenated baseline paths of a Dijkstra search (cost = baseline length) over on-route lanes from
   the starting lane to the last of the next 30 route roadblocks (the deepest, cheapest path when none reaches it).

The map window is the one the importer reads (every object within ``map_margin_m`` of the log's ego path), so a
route that runs beyond it is searched only within it; the labels need the centerline near the ego (4 s of driving),
which the window covers with a margin of ``map_margin_m``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Final, Mapping, Sequence

import numpy as np

from dawam_core.se2 import wrap_angle
from pipeline.geometry import points_in_polygon
from pipeline.pdm.geometry import ego_footprint, point_segment_distances, polygon_distance
from pipeline.sources.navsim.nuplan_map import MapLane, MapRoadblock, NuPlanMapData
from pipeline.types import PACIFICA, EgoSpec

__all__ = ["RouteGraph", "RoutePlan", "discrete_path", "plan_route"]

PROXIMAL_RADIUS_M: Final[float] = 1.0
HEADING_THRESH_RAD: Final[float] = np.pi / 4
DISPLACEMENT_THRESH_M: Final[float] = 3.0
BFS_DEPTH_BACKWARD: Final[int] = 15
BFS_DEPTH_FORWARD: Final[int] = 30
DIJKSTRA_ROADBLOCKS: Final[int] = 30
LOOP_AREA_M2: Final[float] = 1.0
LOOP_AREA_CELL_M: Final[float] = 0.1  # grid used to measure roadblock-connector overlaps (no polygon clipping here)


@dataclass(frozen=True)
class RoutePlan:
    """One scene's route as NAVSIM's metric cache holds it (map frame)."""

    roadblock_ids: tuple[str, ...]  # corrected route
    route_lane_ids: tuple[str, ...]  # interior lanes / lane connectors of the corrected route roadblocks
    start_lane_id: str
    lane_path: tuple[str, ...]  # the Dijkstra result
    centerline: np.ndarray  # (C, 3) x, y, heading: the lanes' baseline paths, concatenated
    speed_limit_mps: float | None  # of the starting lane (PDM-Closed's IDM target; None = fallback)


def discrete_path(line_xy: np.ndarray) -> np.ndarray:
    """(n, 3) poses of a baseline path: each point with the heading of the segment that leaves it (the last point
    repeats the last segment's), as nuPlan's polyline map objects give their ``discrete_path``."""
    d = np.diff(line_xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.column_stack([line_xy, np.append(h, h[-1:])])


def _point_polygon_distance(p: np.ndarray, ring: np.ndarray) -> float:
    """Distance of a point to a polygon (0 inside)."""
    if points_in_polygon(p[None], ring)[0]:
        return 0.0
    return float(point_segment_distances(p[None], ring, np.roll(ring, -1, axis=0)).min())


def _overlap_area_m2(ring_a: np.ndarray, ring_b: np.ndarray, cell_m: float = LOOP_AREA_CELL_M) -> float:
    """Overlap area of two polygons, measured on a grid of ``cell_m`` cells over their common bounding box."""
    lo = np.maximum(ring_a.min(0), ring_b.min(0))
    hi = np.minimum(ring_a.max(0), ring_b.max(0))
    if np.any(hi <= lo):
        return 0.0
    xs = np.arange(lo[0] + cell_m / 2, hi[0], cell_m)
    ys = np.arange(lo[1] + cell_m / 2, hi[1], cell_m)
    if not len(xs) or not len(ys):
        return 0.0
    pts = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    inside = points_in_polygon(pts, ring_a)
    inside[inside] = points_in_polygon(pts[inside], ring_b)
    return float(inside.sum()) * cell_m * cell_m


class RouteGraph:
    """Roadblocks (and connectors) with their lanes, by id, over one map read: built once per log and shared by its
    scenes (the lanes' discrete paths are computed once, the roadblocks ordered and boxed once)."""

    def __init__(self, data: NuPlanMapData):
        self.data = data
        self.lanes: Mapping[str, MapLane] = data.lanes
        self.blocks: Mapping[str, MapRoadblock] = data.roadblocks
        self._paths: dict[str, np.ndarray] = {}
        # NAVSIM's proximity query order: the ROADBLOCK layer, then ROADBLOCK_CONNECTOR, each by feature id
        self.order = sorted(self.blocks, key=lambda k: (self.blocks[k].is_connector, _num(k)))
        self._bbox = np.array([[*self.blocks[k].polygon.min(0), *self.blocks[k].polygon.max(0)] for k in self.order]
                              ).reshape(-1, 4)

    def near(self, p: np.ndarray, radius_m: float) -> list[str]:
        """Roadblocks (in :attr:`order`) whose bounding box comes within ``radius_m`` of point ``p``."""
        b = self._bbox
        ok = (b[:, 0] - radius_m <= p[0]) & (p[0] <= b[:, 2] + radius_m) & (b[:, 1] - radius_m <= p[1]) \
            & (p[1] <= b[:, 3] + radius_m)
        return [self.order[i] for i in np.flatnonzero(ok)]

    def path(self, lane_id: str) -> np.ndarray:
        if lane_id not in self._paths:
            self._paths[lane_id] = discrete_path(self.lanes[lane_id].baseline)
        return self._paths[lane_id]

    def interior(self, block_id: str) -> list[str]:
        return [lid for lid in self.blocks[block_id].lane_ids if lid in self.lanes]

    def block_edges(self, block_id: str, forward: bool) -> list[str]:
        b = self.blocks.get(block_id)
        if b is None:
            return []
        return [e for e in (b.outgoing if forward else b.incoming) if e in self.blocks]


def _roadblock_candidates(g: RouteGraph, pose: np.ndarray, route_ids: Sequence[str]) -> tuple[str, list[str]]:
    """``get_current_roadblock_candidates``: the most promising starting roadblock and the candidate list."""
    p = pose[:2]
    cands = [k for k in g.near(p, PROXIMAL_RADIUS_M)
             if _point_polygon_distance(p, g.blocks[k].polygon) <= PROXIMAL_RADIUS_M]
    if not cands:  # the nearest roadblock and the nearest connector
        for conn in (False, True):
            layer = [k for k in g.order if g.blocks[k].is_connector == conn]
            if layer:
                cands.append(min(layer, key=lambda k: _point_polygon_distance(p, g.blocks[k].polygon)))
    if not cands:
        raise ValueError("no roadblock in the map window")
    on_route, on_err, other, other_err, disp_all = [], [], [], [], []
    route_set = set(route_ids)
    for k in cands:
        best_d = np.inf
        for lid in g.interior(k):
            path = g.path(lid)
            dist = np.hypot(path[:, 0] - p[0], path[:, 1] - p[1])
            i = int(np.argmin(dist))
            head_err = abs(float(wrap_angle(path[i, 2] - pose[2])))
            best_d = min(best_d, float(dist[i]))
            if head_err < HEADING_THRESH_RAD and dist[i] < DISPLACEMENT_THRESH_M:
                (on_route if k in route_set else other).append(k)
                (on_err if k in route_set else other_err).append(float(dist[i]))
        disp_all.append(best_d)
    if on_route:
        return on_route[int(np.argmin(on_err))], on_route
    if other:
        return other[int(np.argmin(other_err))], other
    return cands[int(np.argmin(disp_all))], cands


def _num(k: str) -> tuple[int, str]:
    return (int(k), k) if k.isdigit() else (1 << 62, k)


def _bfs(g: RouteGraph, start: str, targets: Sequence[str], max_depth: int, forward: bool
         ) -> tuple[list[str], bool]:
    """``BreadthFirstSearchRoadBlock.search``: level-order search with a depth sentinel; returns the path (start
    first for a forward search, the found block first for a backward one) and whether a target was reached."""
    queue: deque[str | None] = deque([start, None])
    parent: dict[tuple[str, int], str | None] = {(start, 1): None}
    end, end_depth, depth = start, 1, 1
    found = False
    tset = set(targets)
    while queue:
        cur = queue.popleft()
        if depth > max_depth:
            break
        if cur is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if cur in tset and depth <= max_depth:
            end, end_depth, found = cur, depth, True
            break
        for nxt in g.block_edges(cur, forward):
            queue.append(nxt)
            parent[(nxt, depth + 1)] = cur
            end, end_depth = nxt, depth + 1
    path = [end]
    d = end_depth
    while parent.get((path[-1], d)) is not None:
        path.append(parent[(path[-1], d)])  # type: ignore[arg-type]
        d -= 1
    if forward:
        path.reverse()
    return path, found


def _correct_route(g: RouteGraph, pose: np.ndarray, route_ids: list[str]) -> list[str]:
    """``route_roadblock_correction`` (fixes 1-3)."""
    start, start_cands = _roadblock_candidates(g, pose, route_ids)
    route = list(route_ids)
    if start not in route and route:
        path, found = _bfs(g, route[0], start_cands, BFS_DEPTH_BACKWARD, forward=False)
        if found:
            route[:0] = path[:-1]
        else:
            path, found = _bfs(g, start, route[:3], BFS_DEPTH_FORWARD, forward=True)
            if found:
                end_idx = route.index(path[-1])
                route = path + route[end_idx + 1:]
    inserts: dict[int, list[str]] = {}
    for i in range(len(route) - 1):
        if route[i] in g.block_edges(route[i + 1], forward=False):
            continue
        path, found = _bfs(g, route[i], [route[i + 1]], BFS_DEPTH_FORWARD, forward=True)
        if found and len(path) >= 3:
            inserts[i] = path[1:-1]
    offset = 1
    for i, path in inserts.items():
        route[i + offset:i + offset] = path
        offset += len(path)
    return _cut_loops(g, route)


def _cut_loops(g: RouteGraph, route: list[str]) -> list[str]:
    """``remove_route_loops``: cut the route at the first roadblock connector that overlaps an earlier one by more
    than 1 m² (the first connector only seeds the check)."""
    seen: list[np.ndarray] = []
    for idx, rid in enumerate(route):
        b = g.blocks.get(rid)
        if b is None or not b.is_connector:
            continue
        if not seen:
            seen.append(b.polygon)
            continue
        if idx and any(_overlap_area_m2(b.polygon, poly) > LOOP_AREA_M2 for poly in seen):
            return route[:idx]
        seen.append(b.polygon)
    return route


def _starting_lane(g: RouteGraph, pose: np.ndarray, route_lanes: Sequence[str], ego: EgoSpec) -> str:
    """``_get_starting_lane``."""
    p = pose[:2]
    hits, errs = [], []
    for lid in route_lanes:
        if points_in_polygon(p[None], g.lanes[lid].polygon)[0]:
            path = g.path(lid)
            i = int(np.argmin(np.hypot(path[:, 0] - p[0], path[:, 1] - p[1])))
            hits.append(lid)
            errs.append(abs(float(wrap_angle(path[i, 2] - pose[2]))))
    if hits:
        return hits[int(np.argmin(errs))]
    box = ego_footprint(pose, ego.length_m, ego.width_m, ego.rear_axle_to_center_m)
    center = box.mean(0)
    best, best_d = "", np.inf
    for lid in route_lanes:
        if points_in_polygon(center[None], g.lanes[lid].polygon)[0]:
            return lid
        d = polygon_distance(g.lanes[lid].polygon, box)
        if d < best_d:
            best, best_d = lid, d
    if not best:
        raise ValueError("no on-route lane in the map window")
    return best


def _dijkstra(g: RouteGraph, start: str, candidates: Sequence[str], target_block: str) -> tuple[list[str], bool]:
    """Nuplan-garage's lane-level Dijkstra (cost = baseline length; list-based queue, first minimum wins)."""
    cand = set(candidates)
    length = {}

    def cost(lid: str) -> float:
        if lid not in length:
            b = g.lanes[lid].baseline
            length[lid] = float(np.hypot(*np.diff(b, axis=0).T).sum())
        return length[lid]

    queue, frontier, dist, depth = [start], [start], [1.0], [1]
    parent: dict[str, str | None] = {start: None}
    expanded: list[str] = []
    exp_dist: list[float] = []
    exp_depth: list[int] = []
    end, found = start, False
    while queue:
        d, i = min((val, k) for k, val in enumerate(dist))
        cur, cur_depth = queue[i], depth[i]
        del dist[i], queue[i], frontier[i], depth[i]
        if g.lanes[cur].roadblock_id == target_block:
            end, found = cur, True
            break
        expanded.append(cur)
        exp_dist.append(d)
        exp_depth.append(cur_depth)
        for nxt in g.lanes[cur].outgoing:
            if nxt not in cand or nxt not in g.lanes:
                continue
            alt = d + cost(nxt)
            if nxt not in expanded and nxt not in frontier:
                parent[nxt] = cur
                queue.append(nxt)
                frontier.append(nxt)
                dist.append(alt)
                depth.append(cur_depth + 1)
                end = nxt
            elif nxt in frontier:
                j = frontier.index(nxt)
                if alt < dist[j]:
                    parent[nxt] = cur
                    dist[j] = alt
                    depth[j] = cur_depth + 1
    if not found:
        deepest = max(exp_depth)
        at = [k for k, dd in enumerate(exp_depth) if dd == deepest]
        _, k = min((exp_dist[k], n) for n, k in enumerate(at))
        end = expanded[at[k]]
    path = [end]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])  # type: ignore[arg-type]
    path.reverse()
    return path, found


def plan_route(data: NuPlanMapData | RouteGraph, rear_axle_pose: np.ndarray, roadblock_ids: Sequence[str],
               ego: EgoSpec = PACIFICA) -> RoutePlan:
    """The metric cache's route, on-route lanes and centerline for an ego at ``rear_axle_pose`` (x, y, heading in
    the map frame) with the frame's route ``roadblock_ids``; pass a :class:`RouteGraph` to share its per-map work
    across the scenes of a log.

    Raises:
        ValueError: the window holds no roadblock / no on-route lane, or the route names no known roadblock.
    """
    g = data if isinstance(data, RouteGraph) else RouteGraph(data)
    pose = np.asarray(rear_axle_pose, np.float64)
    route = [r for r in dict.fromkeys(str(r) for r in roadblock_ids)]
    unknown = [r for r in route if r not in g.blocks]
    if unknown:  # NAVSIM fails on them too (the map API returns None); we keep the known ones and say so upstream
        route = [r for r in route if r in g.blocks]
    if not route:
        raise ValueError(f"none of the route roadblocks {list(roadblock_ids)[:5]} is in the map window")
    route = _correct_route(g, pose, route)
    lanes = list(dict.fromkeys(lid for rid in route for lid in g.interior(rid)))
    if not lanes:
        raise ValueError(f"the route roadblocks {route[:5]} have no lanes in the map window")
    start = _starting_lane(g, pose, lanes, ego)
    start_rb = g.lanes[start].roadblock_id
    start_idx = route.index(start_rb) if start_rb in route else 0
    window = route[start_idx:start_idx + DIJKSTRA_ROADBLOCKS]
    lane_path, _ = _dijkstra(g, start, lanes, window[-1])
    centerline = np.concatenate([g.path(lid) for lid in lane_path], axis=0)
    return RoutePlan(roadblock_ids=tuple(route), route_lane_ids=tuple(lanes), start_lane_id=start,
                     lane_path=tuple(lane_path), centerline=centerline,
                     speed_limit_mps=g.lanes[start].speed_limit_mps)
