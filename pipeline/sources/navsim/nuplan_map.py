"""nuPlan maps (``map.gpkg``) as NAVSIM / nuplan-devkit read them, through :mod:`.gpkg`.

Layout of a maps root (``$NUPLAN_MAPS_ROOT``)::

    nuplan-maps-v1.0.json                 location -> {"version": ..., ...}
    <location>/<version>/map.gpkg         layers in EPSG:4326; meta.projectedCoordSystem = the metric UTM CRS

Layers read (nuplan-devkit's ``SemanticMapLayer`` -> GeoPackage table) and the meaning of their columns, as
nuplan-devkit's ``nuplan/common/maps/nuplan_map/`` uses them:

=====================  ==========================================  =================================================
semantic layer         table                                       columns used
=====================  ==========================================  =================================================
LANE                   ``lanes_polygons``                          ``lane_group_fid`` (its roadblock), ``lane_index``
                                                                   (0 = leftmost; neighbours are index -1 / +1 in the
                                                                   same roadblock), ``left/right_boundary_fid``
                                                                   (``boundaries``), ``speed_limit_mps``
LANE_CONNECTOR         ``lane_connectors`` (baseline LineString)   ``exit_lane_fid`` (the lane it leaves = its
                                                                   incoming edge), ``entry_lane_fid`` (the lane it
                                                                   enters = its outgoing edge),
                                                                   ``lane_group_connector_fid`` (its roadblock
                                                                   connector), ``speed_limit_mps``
(connector polygon)    ``gen_lane_connectors_scaled_width_        ``lane_connector_fid``,
                       polygons``                                  ``left/right_boundary_fid``
ROADBLOCK              ``lane_groups_polygons``                    polygon; incoming/outgoing = the roadblock
                                                                   connectors whose ``to``/``from_lane_group_fid`` is it
ROADBLOCK_CONNECTOR    ``lane_group_connectors``                   ``from_lane_group_fid``, ``to_lane_group_fid``,
                                                                   ``intersection_fid``
BASELINE_PATHS         ``baseline_paths``                          ``lane_fid`` or ``lane_connector_fid``
BOUNDARIES             ``boundaries``                              ``boundary_type_fid``
INTERSECTION           ``intersections``                           ``intersection_type_fid``, ``is_signaled``
STOP_LINE              ``stop_polygons``                           ``stop_polygon_type_fid``, ``lane_fid``
CARPARK_AREA, WALKWAYS, CROSSWALK, (generic drivable)  ``carpark_areas``, ``walkways``, ``crosswalks``,
                       ``generic_drivable_areas``                  polygon only
=====================  ==========================================  =================================================

A lane's incoming edges are the lane connectors whose ``entry_lane_fid`` is the lane, its outgoing edges those whose
``exit_lane_fid`` is the lane. Lane boundaries are shared by neighbouring lanes, so their stored direction is not
always the driving direction: :class:`MapLane` orients each one along the lane's baseline path.

The optional layers (carpark areas, generic drivable areas, walkways, crosswalks, stop polygons) are empty when a map
lacks them (real nuPlan maps have them all; the fixture's placeholder maps do not); the lane-graph layers are required.
"""

from __future__ import annotations

import json
import os
import threading
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from pipeline.sources.navsim.gpkg import Geometry, GeoPackage, GpkgError, Layer, Reprojector
from pipeline.types import Lane, MapData, MapPolygon

__all__ = ["AREA_LAYERS", "MAP_VERSION", "REQUIRED_LAYERS", "MapArea", "MapLane", "MapRoadblock", "NuPlanMap",
           "NuPlanMapData", "NuPlanMapError", "load_nuplan_map", "map_path", "read_map_versions"]

MAP_VERSION: Final[str] = "nuplan-maps-v1.0"

REQUIRED_LAYERS: Final[tuple[str, ...]] = (
    "lanes_polygons", "lane_connectors", "gen_lane_connectors_scaled_width_polygons", "lane_groups_polygons",
    "lane_group_connectors", "baseline_paths", "boundaries", "intersections",
)
# table -> the semantic layer name the toolkit uses for it
AREA_LAYERS: Final[dict[str, str]] = {
    "intersections": "INTERSECTION",
    "carpark_areas": "CARPARK_AREA",
    "generic_drivable_areas": "DRIVABLE_AREA",
    "walkways": "WALKWAYS",
    "crosswalks": "CROSSWALK",
    "stop_polygons": "STOP_LINE",
}


class NuPlanMapError(ValueError):
    """A maps root, version file or map that cannot be used; one line naming the file and what is wrong."""


def read_map_versions(maps_root: str | Path, map_version: str = MAP_VERSION) -> dict[str, str]:
    """``<maps_root>/<map_version>.json`` -> location -> map version."""
    path = Path(maps_root) / f"{map_version}.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise NuPlanMapError(f"{path}: map version file not found (is {maps_root} a nuPlan maps root?)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise NuPlanMapError(f"{path}: cannot read the map version file ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise NuPlanMapError(f"{path}: expected an object location -> {{version, ...}}")
    out = {}
    for loc, rec in data.items():
        if not isinstance(rec, dict) or not isinstance(rec.get("version"), str):
            raise NuPlanMapError(f"{path}: location '{loc}' has no string 'version'")
        out[str(loc)] = rec["version"]
    return out


def map_path(maps_root: str | Path, location: str, map_version: str = MAP_VERSION) -> Path:
    """The ``map.gpkg`` of ``location`` (an unknown location or a missing file is an error)."""
    versions = read_map_versions(maps_root, map_version)
    if location not in versions:
        raise NuPlanMapError(f"{Path(maps_root) / (map_version + '.json')}: unknown map location '{location}' "
                             f"(known: {sorted(versions)})")
    p = Path(maps_root) / location / versions[location] / "map.gpkg"
    if not p.is_file():
        raise NuPlanMapError(f"{p}: map file of location '{location}' version {versions[location]} not found")
    return p


@dataclass(frozen=True)
class MapLane:
    """A lane or a lane connector (``is_connector``), coordinates (n, 2) in the map's UTM frame.

    ``polygon`` is the exterior ring, open (closing vertex dropped); ``baseline`` the centerline along the driving
    direction; ``left``/``right`` the boundaries oriented along it (empty (0, 2) when the map has none).
    """

    lane_id: str
    is_connector: bool
    roadblock_id: str
    polygon: np.ndarray
    baseline: np.ndarray
    left: np.ndarray
    right: np.ndarray
    speed_limit_mps: float | None
    incoming: tuple[str, ...]
    outgoing: tuple[str, ...]
    left_neighbor: str = ""
    right_neighbor: str = ""
    lane_index: int = -1


@dataclass(frozen=True)
class MapRoadblock:
    """A roadblock (``lane_groups_polygons``) or a roadblock connector (``lane_group_connectors``)."""

    roadblock_id: str
    is_connector: bool
    polygon: np.ndarray
    lane_ids: tuple[str, ...]
    incoming: tuple[str, ...]
    outgoing: tuple[str, ...]
    intersection_id: str = ""


@dataclass(frozen=True)
class MapArea:
    """A polygon of an area layer (:data:`AREA_LAYERS`): open exterior ring, holes, and its attribute columns."""

    area_id: str
    layer: str
    polygon: np.ndarray
    holes: tuple[np.ndarray, ...] = ()
    attrs: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class NuPlanMapData:
    """The map objects of one read (whole map or a window), in the map's projected CRS."""

    location: str
    version: str
    crs: str
    window: tuple[float, float, float, float] | None
    lanes: dict[str, MapLane]
    roadblocks: dict[str, MapRoadblock]
    areas: dict[str, tuple[MapArea, ...]]

    def to_map_data(self) -> MapData:
        """The toolkit's :class:`MapData`: drivable = ROADBLOCK + INTERSECTION + CARPARK_AREA polygons (NAVSIM's DAC
        layers), lanes = lanes + lane connectors (``is_intersection``, i.e. LANE_CONNECTOR in scenes) with their
        baseline paths and boundaries, crosswalks. Polygon holes are dropped (MapPolygon has none)."""
        drivable = [MapPolygon(rb.roadblock_id, rb.polygon, "ROADBLOCK")
                    for rb in self.roadblocks.values() if not rb.is_connector]
        for table, layer in (("intersections", "INTERSECTION"), ("carpark_areas", "CARPARK_AREA")):
            drivable += [MapPolygon(a.area_id, a.polygon, layer) for a in self.areas.get(table, ())]
        lanes = []
        for ln in self.lanes.values():
            left = ln.left if len(ln.left) >= 2 else ln.baseline
            right = ln.right if len(ln.right) >= 2 else ln.baseline
            lanes.append(Lane(lane_id=ln.lane_id, left_xy=left, right_xy=right, center_xy=ln.baseline,
                              is_intersection=ln.is_connector, predecessors=ln.incoming, successors=ln.outgoing,
                              left_neighbor=ln.left_neighbor, right_neighbor=ln.right_neighbor, lane_type="VEHICLE"))
        cws = [MapPolygon(a.area_id, a.polygon, "CROSSWALK") for a in self.areas.get("crosswalks", ())]
        return MapData(drivable=tuple(drivable), lanes=tuple(lanes), crosswalks=tuple(cws))


def _open_ring(xy: np.ndarray) -> np.ndarray:
    return xy[:-1] if len(xy) > 1 and np.array_equal(xy[0], xy[-1]) else xy


def _sid(v: Any) -> str:
    """Feature ids as nuplan-devkit's strings: integers without a fraction, '' for NULL / empty."""
    if v is None or v == "":
        return ""
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    return str(v)


def _orient(line: np.ndarray, along: np.ndarray) -> np.ndarray:
    """``line`` reversed when its start is nearer the end of ``along`` than its end is."""
    if len(line) < 2 or len(along) < 2:
        return line
    fwd = np.linalg.norm(line[0] - along[0]) + np.linalg.norm(line[-1] - along[-1])
    rev = np.linalg.norm(line[-1] - along[0]) + np.linalg.norm(line[0] - along[-1])
    return line[::-1].copy() if rev < fwd else line


class NuPlanMap:
    """One ``map.gpkg``: its meta (location, version, ``projectedCoordSystem``) and windowed reads of the layers."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._gpkg = GeoPackage(self.path)
        self._lock = threading.Lock()
        self._edges: tuple[dict[str, list[str]], ...] | None = None
        if not self._gpkg.has_table("meta"):
            raise GpkgError(f"{self.path}: no 'meta' table (nuPlan maps store projectedCoordSystem there)")
        meta = self._gpkg.read_table("meta")
        if "key" not in meta or "value" not in meta:
            raise GpkgError(f"{self.path}: table 'meta' needs columns key, value (has {sorted(meta)})")
        self.meta = {str(k): str(v) for k, v in zip(meta["key"], meta["value"])}
        if not self.meta.get("projectedCoordSystem"):
            raise GpkgError(f"{self.path}: table 'meta' has no 'projectedCoordSystem' (the map's metric CRS)")
        self.crs = self.meta["projectedCoordSystem"]
        layers = self._gpkg.layers()
        missing = [t for t in REQUIRED_LAYERS if t not in layers]
        if missing:
            raise GpkgError(f"{self.path}: missing map layer(s) {missing} (has {sorted(layers)})")
        srs = {layers[t].srs_id for t in REQUIRED_LAYERS}
        if len(srs) != 1:
            raise GpkgError(f"{self.path}: map layers use several srs ids {sorted(srs)}")
        self.source_crs = self._gpkg.srs(srs.pop())
        self._proj = Reprojector(self.source_crs, self.crs)
        self.location = self.meta.get("location", "")
        self.version = self.meta.get("version", "")

    def close(self) -> None:
        self._gpkg.close()

    def _read(self, table: str, columns: list[str] | None, window: tuple[float, float, float, float] | None,
              match: tuple[str, Any] | None = None, optional: bool = False) -> Layer | None:
        if optional and table not in self._gpkg.layers():
            return None
        lay = self._gpkg.read_layer(table, columns, window=window, match=match)
        geoms = self._proj.geometries(lay.geometry)
        return Layer(lay.name, lay.fid, lay.columns, geoms)

    def _polygon(self, table: str, fid: int, g: Geometry | None) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        if g is None or g.is_empty or g.kind not in ("POLYGON", "MULTIPOLYGON"):
            kind = "NULL" if g is None else g.kind
            raise GpkgError(f"{self.path}: layer '{table}' fid {fid}: expected a polygon, got {kind}")
        rings = g.parts[0]
        ext = _open_ring(rings[0][:, :2])
        if len(ext) < 3:
            raise GpkgError(f"{self.path}: layer '{table}' fid {fid}: exterior ring has {len(ext)} < 3 vertices")
        return ext, tuple(_open_ring(r[:, :2]) for r in rings[1:])

    def _line(self, table: str, fid: int, g: Geometry | None) -> np.ndarray:
        if g is None or g.is_empty or g.kind not in ("LINESTRING", "MULTILINESTRING"):
            kind = "NULL" if g is None else g.kind
            raise GpkgError(f"{self.path}: layer '{table}' fid {fid}: expected a linestring, got {kind}")
        line = np.concatenate([p[0][:, :2] for p in g.parts], axis=0)
        if len(line) < 2:
            raise GpkgError(f"{self.path}: layer '{table}' fid {fid}: linestring has {len(line)} < 2 points")
        return line

    def _graph(self) -> tuple[dict[str, list[str]], ...]:
        """Incoming / outgoing edges of lanes and roadblocks over the whole map (attribute columns only, read once),
        so edges that leave a window are still known."""
        if self._edges is None:
            lane_in, lane_out = self._connector_edges("lane_connectors", "exit_lane_fid", "entry_lane_fid")
            rb_in, rb_out = self._connector_edges("lane_group_connectors", "from_lane_group_fid", "to_lane_group_fid")
            self._edges = (lane_in, lane_out, rb_in, rb_out)
        return self._edges

    def _connector_edges(self, table: str, from_col: str, to_col: str) -> tuple[dict[str, list[str]], ...]:
        """(incoming, outgoing): for each object id, the connectors of ``table`` that end / start at it."""
        t = self._gpkg.read_table(table, ("fid", from_col, to_col))
        incoming: dict[str, list[str]] = defaultdict(list)
        outgoing: dict[str, list[str]] = defaultdict(list)
        for f, fr, to in zip(t["fid"], t[from_col], t[to_col]):
            outgoing[_sid(fr)].append(_sid(f))
            incoming[_sid(to)].append(_sid(f))
        return dict(incoming), dict(outgoing)

    def read(self, window: tuple[float, float, float, float] | None = None) -> NuPlanMapData:
        """Map objects whose bounding box meets ``window`` (``xmin, ymin, xmax, ymax`` in the map's UTM frame; the
        whole map when None). The lane graph keeps ids of edges outside the window (they are simply not in
        ``lanes``)."""
        with self._lock:
            return self._read_all(window)

    def _read_all(self, window: tuple[float, float, float, float] | None) -> NuPlanMapData:
        src_win = self._proj.window_to_source(window) if window is not None else None
        lanes_t = self._read("lanes_polygons", ["lane_group_fid", "lane_index", "left_boundary_fid",
                                                "right_boundary_fid", "speed_limit_mps"], src_win)
        lc_t = self._read("lane_connectors", ["exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid",
                                              "speed_limit_mps"], src_win)
        assert lanes_t is not None and lc_t is not None
        lane_ids = [int(f) for f in lanes_t.fid]
        lc_ids = [int(f) for f in lc_t.fid]
        lcp_t = self._read("gen_lane_connectors_scaled_width_polygons",
                           ["lane_connector_fid", "left_boundary_fid", "right_boundary_fid"], None,
                           match=("lane_connector_fid", lc_ids))
        base_l = self._read("baseline_paths", ["lane_fid", "lane_connector_fid"], None, match=("lane_fid", lane_ids))
        base_c = self._read("baseline_paths", ["lane_fid", "lane_connector_fid"], None,
                            match=("lane_connector_fid", lc_ids))
        assert lcp_t is not None and base_l is not None and base_c is not None
        bnd_ids = set(lanes_t.column("left_boundary_fid")) | set(lanes_t.column("right_boundary_fid"))
        bnd_ids |= set(lcp_t.column("left_boundary_fid")) | set(lcp_t.column("right_boundary_fid"))
        bnd_t = self._read("boundaries", [], None, match=("fid", bnd_ids))
        assert bnd_t is not None
        boundaries = {int(f): self._line("boundaries", int(f), g) for f, g in zip(bnd_t.fid, bnd_t.geometry)}
        baseline: dict[str, np.ndarray] = {}
        for tab, key in ((base_l, "lane_fid"), (base_c, "lane_connector_fid")):
            for f, owner, g in zip(tab.fid, tab.column(key), tab.geometry):
                if _sid(owner):
                    baseline[_sid(owner)] = self._line("baseline_paths", int(f), g)

        lane_in, lane_out, _, _ = self._graph()

        lanes: dict[str, MapLane] = {}
        by_group: dict[str, dict[int, str]] = defaultdict(dict)
        for f, rb, idx in zip(lanes_t.fid, lanes_t.column("lane_group_fid"), lanes_t.column("lane_index")):
            if idx is not None:
                by_group[_sid(rb)][int(idx)] = str(int(f))
        for i, f in enumerate(lanes_t.fid):
            lid = str(int(f))
            if lid not in baseline:
                raise GpkgError(f"{self.path}: lane {lid} has no baseline path (baseline_paths.lane_fid)")
            poly, _ = self._polygon("lanes_polygons", int(f), lanes_t.geometry[i])
            rb = _sid(lanes_t.column("lane_group_fid")[i])
            idx_v = lanes_t.column("lane_index")[i]
            idx = int(idx_v) if idx_v is not None else -1
            lb, rbnd = lanes_t.column("left_boundary_fid")[i], lanes_t.column("right_boundary_fid")[i]
            lanes[lid] = MapLane(
                lane_id=lid, is_connector=False, roadblock_id=rb, polygon=poly, baseline=baseline[lid],
                left=_orient(boundaries.get(int(lb), np.zeros((0, 2))) if lb is not None else np.zeros((0, 2)),
                             baseline[lid]),
                right=_orient(boundaries.get(int(rbnd), np.zeros((0, 2))) if rbnd is not None else np.zeros((0, 2)),
                              baseline[lid]),
                speed_limit_mps=_speed(lanes_t.column("speed_limit_mps")[i]),
                incoming=tuple(sorted(lane_in.get(lid, ()))), outgoing=tuple(sorted(lane_out.get(lid, ()))),
                left_neighbor=by_group[rb].get(idx - 1, "") if idx >= 0 else "",
                right_neighbor=by_group[rb].get(idx + 1, "") if idx >= 0 else "",
                lane_index=idx)
        lc_poly = {_sid(c): (int(f), g, lb, rbnd) for f, c, g, lb, rbnd in zip(
            lcp_t.fid, lcp_t.column("lane_connector_fid"), lcp_t.geometry, lcp_t.column("left_boundary_fid"),
            lcp_t.column("right_boundary_fid"))}
        for i, f in enumerate(lc_t.fid):
            lid = str(int(f))
            if lid not in baseline:
                raise GpkgError(f"{self.path}: lane connector {lid} has no baseline path "
                                "(baseline_paths.lane_connector_fid)")
            if lid not in lc_poly:
                raise GpkgError(f"{self.path}: lane connector {lid} has no polygon "
                                "(gen_lane_connectors_scaled_width_polygons.lane_connector_fid)")
            pf, pg, lb, rbnd = lc_poly[lid]
            poly, _ = self._polygon("gen_lane_connectors_scaled_width_polygons", pf, pg)
            lanes[lid] = MapLane(
                lane_id=lid, is_connector=True, roadblock_id=_sid(lc_t.column("lane_group_connector_fid")[i]),
                polygon=poly, baseline=baseline[lid],
                left=_orient(boundaries.get(int(lb), np.zeros((0, 2))) if lb is not None else np.zeros((0, 2)),
                             baseline[lid]),
                right=_orient(boundaries.get(int(rbnd), np.zeros((0, 2))) if rbnd is not None else np.zeros((0, 2)),
                              baseline[lid]),
                speed_limit_mps=_speed(lc_t.column("speed_limit_mps")[i]),
                incoming=(_sid(lc_t.column("exit_lane_fid")[i]),),
                outgoing=(_sid(lc_t.column("entry_lane_fid")[i]),))

        roadblocks = self._roadblocks(src_win, lanes)
        areas: dict[str, tuple[MapArea, ...]] = {}
        for table in AREA_LAYERS:
            lay = self._read(table, None, src_win, optional=True)
            if lay is None:
                areas[table] = ()
                continue
            out = []
            for i, f in enumerate(lay.fid):
                poly, holes = self._polygon(table, int(f), lay.geometry[i])
                out.append(MapArea(str(int(f)), AREA_LAYERS[table], poly, holes,
                                   {c: v[i] for c, v in lay.columns.items()}))
            areas[table] = tuple(out)
        return NuPlanMapData(location=self.location, version=self.version, crs=self.crs, window=window,
                             lanes=lanes, roadblocks=roadblocks, areas=areas)

    def _roadblocks(self, src_win: tuple[float, float, float, float] | None,
                    lanes: dict[str, MapLane]) -> dict[str, MapRoadblock]:
        rb_t = self._read("lane_groups_polygons", [], src_win)
        rbc_t = self._read("lane_group_connectors", ["from_lane_group_fid", "to_lane_group_fid", "intersection_fid"],
                           src_win)
        assert rb_t is not None and rbc_t is not None
        _, _, rb_in, rb_out = self._graph()
        members: dict[str, list[str]] = defaultdict(list)
        for ln in lanes.values():
            members[ln.roadblock_id].append(ln.lane_id)
        out: dict[str, MapRoadblock] = {}
        for f, g in zip(rb_t.fid, rb_t.geometry):
            rid = str(int(f))
            poly, _ = self._polygon("lane_groups_polygons", int(f), g)
            out[rid] = MapRoadblock(rid, False, poly, tuple(sorted(members.get(rid, ()))),
                                    tuple(sorted(rb_in.get(rid, ()))), tuple(sorted(rb_out.get(rid, ()))))
        for i, f in enumerate(rbc_t.fid):
            rid = str(int(f))
            poly, _ = self._polygon("lane_group_connectors", int(f), rbc_t.geometry[i])
            out[rid] = MapRoadblock(rid, True, poly, tuple(sorted(members.get(rid, ()))),
                                    (_sid(rbc_t.column("from_lane_group_fid")[i]),),
                                    (_sid(rbc_t.column("to_lane_group_fid")[i]),),
                                    _sid(rbc_t.column("intersection_fid")[i]))
        return out


def _speed(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if np.isfinite(f) else None


_CACHE: dict[tuple[int, str, str, str], NuPlanMap] = {}
_CACHE_LOCK = threading.Lock()


def load_nuplan_map(maps_root: str | Path, location: str, map_version: str = MAP_VERSION) -> NuPlanMap:
    """The :class:`NuPlanMap` of ``location``, opened once per process per (maps root, location, version); the
    process id is part of the key, so a forked worker never reuses its parent's sqlite connection."""
    path = map_path(maps_root, location, map_version)
    key = (os.getpid(), str(Path(maps_root).resolve()), location, path.parent.name)
    with _CACHE_LOCK:
        m = _CACHE.get(key)
        if m is None:
            m = _CACHE[key] = NuPlanMap(path)
        return m
