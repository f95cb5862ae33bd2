"""nuPlan maps through our GeoPackage reader: layers, lane graph, roadblocks, and the polygons NAVSIM cached."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_data

pytest.importorskip("pyproj", reason="pyproj (a dependency of import-navsim) is not installed")

from pipeline.sources.navsim.gpkg import GpkgError  # noqa: E402
from pipeline.sources.navsim.nuplan_map import NuPlanMap, NuPlanMapError, load_nuplan_map, map_path  # noqa: E402

LOC = "us-nv-las-vegas-strip"
TOKENS = ("b3ecdd54fa1393d8", "17bf81bdb7f51e07", "cb2d774df7ea55b8")


@pytest.fixture(scope="module")
def fixture() -> Path:
    return shared_data("navsim_fixture")


@pytest.fixture(scope="module")
def whole(fixture: Path):
    return load_nuplan_map(fixture / "maps", LOC).read()


def _maps_copy(fixture: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A maps root with only the Las Vegas map, copied so that tests may damage it."""
    root = tmp_path / "maps"
    src = map_path(fixture / "maps", LOC)
    dst = root / LOC / src.parent.name / "map.gpkg"
    dst.parent.mkdir(parents=True)
    shutil.copyfile(src, dst)
    (root / "nuplan-maps-v1.0.json").write_text(json.dumps({LOC: {"version": src.parent.name, "layers": {}}}))
    return root, dst


def test_lane_graph_and_roadblocks(fixture: Path, whole) -> None:
    man = json.loads((fixture / "manifest.json").read_text())
    assert whole.crs == man["crs"] and whole.location == LOC
    # the logged ego path: lane -> connector -> lane ... each the outgoing edge of the previous
    path = man["ego_lane_path"]
    for a, b in zip(path, path[1:]):
        assert b in whole.lanes[a].outgoing and a in whole.lanes[b].incoming
    # roadblock membership: the route roadblocks hold the ego's lanes, in order, alternating roadblock / connector
    for lane_id, rb in zip(path, man["route"]):
        assert whole.lanes[lane_id].roadblock_id == rb and lane_id in whole.roadblocks[rb].lane_ids
        assert whole.roadblocks[rb].is_connector == whole.lanes[lane_id].is_connector
    for a, b in zip(man["route"], man["route"][1:]):
        assert b in whole.roadblocks[a].outgoing and a in whole.roadblocks[b].incoming
    # connectors: exactly one incoming (exit lane) and one outgoing (entry lane)
    for ln in whole.lanes.values():
        if ln.is_connector:
            assert len(ln.incoming) == len(ln.outgoing) == 1
            assert np.linalg.norm(ln.baseline[0] - whole.lanes[ln.incoming[0]].baseline[-1]) < 0.5
            assert np.linalg.norm(ln.baseline[-1] - whole.lanes[ln.outgoing[0]].baseline[0]) < 0.5


def test_neighbours_and_boundaries_are_on_the_right_side(whole) -> None:
    n_pairs = 0
    for ln in whole.lanes.values():
        d = ln.baseline[-1] - ln.baseline[0]
        left_normal = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        mid = ln.baseline[len(ln.baseline) // 2]
        if len(ln.left) and len(ln.right):
            assert (ln.left[len(ln.left) // 2] - mid) @ left_normal > 0
            assert (ln.right[len(ln.right) // 2] - mid) @ left_normal < 0
            # boundaries run along the driving direction
            assert (ln.left[-1] - ln.left[0]) @ d > 0 and (ln.right[-1] - ln.right[0]) @ d > 0
        if ln.left_neighbor:
            other = whole.lanes[ln.left_neighbor]
            assert (other.baseline[len(other.baseline) // 2] - mid) @ left_normal > 0
            assert other.right_neighbor == ln.lane_id
            n_pairs += 1
    assert n_pairs >= 8


def test_polygons_equal_navsims_cached_drivable_map(fixture: Path, whole) -> None:
    md = whole.to_map_data()
    drivable = {p.poly_id: p for p in md.drivable}
    lanes = {ln.lane_id: ln for ln in md.lanes}
    for token in TOKENS:
        z = np.load(fixture / "results" / f"{token}.npz", allow_pickle=False)
        off, xy = z["drivable_poly_offsets"], z["drivable_poly_xy"]
        seen = set()
        for k, (pid, layer) in enumerate(zip(z["drivable_tokens"], z["drivable_type_names"])):
            ring = xy[off[k] : off[k + 1]]
            assert np.array_equal(ring[0], ring[-1])
            ring = ring[:-1]
            if layer in ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA"):
                mine = drivable[pid]
                assert mine.layer == layer
                got = mine.xy
            else:
                assert layer in ("LANE", "LANE_CONNECTOR")
                assert lanes[pid].is_intersection == (layer == "LANE_CONNECTOR")
                got = whole.lanes[pid].polygon
                # the toolkit's lane polygon (left boundary + reversed right boundary) is the same ring
                np.testing.assert_allclose(lanes[pid].polygon_xy(), ring, rtol=0, atol=1e-3)
            assert got.shape == ring.shape
            assert np.abs(got - ring).max() < 1e-3  # < 1 mm (bit-identical on the fixture)
            seen.add(layer)
        assert seen == {"ROADBLOCK", "LANE", "LANE_CONNECTOR", "INTERSECTION", "CARPARK_AREA"}


def test_window_keeps_what_is_near(fixture: Path, whole) -> None:
    m = load_nuplan_map(fixture / "maps", LOC)
    assert load_nuplan_map(fixture / "maps", LOC) is m  # cached per location / version
    win = (664000.0, 3996900.0, 664080.0, 3997000.0)
    part = m.read(win)
    assert 0 < len(part.lanes) < len(whole.lanes)
    for lid, ln in whole.lanes.items():
        inside = np.any((ln.polygon[:, 0] >= win[0]) & (ln.polygon[:, 0] <= win[2]) & (ln.polygon[:, 1] >= win[1])
                        & (ln.polygon[:, 1] <= win[3]))
        if inside:
            assert lid in part.lanes
            np.testing.assert_array_equal(part.lanes[lid].polygon, ln.polygon)


def test_optional_layers_may_be_absent(fixture: Path) -> None:
    d = load_nuplan_map(fixture / "maps", "us-ma-boston").read()
    assert d.crs == "epsg:32619" and d.lanes and d.areas["crosswalks"] == () and d.areas["carpark_areas"] == ()


def test_unknown_location_and_missing_files(fixture: Path, tmp_path: Path) -> None:
    with pytest.raises(NuPlanMapError, match=r"unknown map location 'us-ca-nowhere' \(known: \['sg-one-north'"):
        map_path(fixture / "maps", "us-ca-nowhere")
    with pytest.raises(NuPlanMapError, match="map version file not found"):
        map_path(tmp_path, LOC)
    root, dst = _maps_copy(fixture, tmp_path)
    dst.unlink()
    with pytest.raises(NuPlanMapError, match="map file of location 'us-nv-las-vegas-strip'"):
        map_path(root, LOC)


def _damage(dst: Path, *sql: str) -> None:
    db = sqlite3.connect(dst)
    # GDAL's R-tree triggers call ST_* functions that plain sqlite3 lacks
    sql_triggers = "SELECT name FROM sqlite_master WHERE type = 'trigger' AND name LIKE 'rtree_%'"
    for (name,) in db.execute(sql_triggers).fetchall():
        db.execute(f'DROP TRIGGER "{name}"')
    for s in sql:
        db.execute(s)
    db.commit()
    db.close()


def test_missing_layer_meta_and_crs(fixture: Path, tmp_path: Path) -> None:
    _, dst = _maps_copy(fixture, tmp_path / "a")
    _damage(dst, "DELETE FROM gpkg_contents WHERE table_name = 'lanes_polygons'")
    with pytest.raises(GpkgError, match=r"missing map layer\(s\) \['lanes_polygons'\]"):
        NuPlanMap(dst)
    _, dst = _maps_copy(fixture, tmp_path / "b")
    _damage(dst, "DELETE FROM meta WHERE key = 'projectedCoordSystem'")
    with pytest.raises(GpkgError, match="no 'projectedCoordSystem'"):
        NuPlanMap(dst)
    _, dst = _maps_copy(fixture, tmp_path / "c")
    _damage(dst, "DROP TABLE meta")
    with pytest.raises(GpkgError, match="no 'meta' table"):
        NuPlanMap(dst)
    _, dst = _maps_copy(fixture, tmp_path / "d")
    _damage(dst, "UPDATE meta SET value = 'epsg:99999999' WHERE key = 'projectedCoordSystem'")
    with pytest.raises(GpkgError, match="unknown CRS"):
        NuPlanMap(dst)


def test_malformed_blob_names_layer_and_fid(fixture: Path, tmp_path: Path) -> None:
    _, dst = _maps_copy(fixture, tmp_path)
    _damage(dst, "UPDATE lanes_polygons SET geom = X'4758000100000000' WHERE fid = 140005")
    with pytest.raises(GpkgError, match=r"layer 'lanes_polygons' fid 140005: not a GeoPackage geometry blob") as e:
        NuPlanMap(dst).read()
    assert "\n" not in str(e.value)
    _, dst = _maps_copy(fixture, tmp_path / "t")
    _damage(dst, "UPDATE lanes_polygons SET geom = substr(geom, 1, length(geom) / 2) WHERE fid = 140007")
    with pytest.raises(GpkgError, match=r"fid 140007: truncated geometry blob"):
        NuPlanMap(dst).read()
