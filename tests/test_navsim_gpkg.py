"""The GeoPackage reader: geometry blobs parsed by our own code, layers and R-tree windows through sqlite3,
lon/lat -> UTM through pyproj."""

from __future__ import annotations

import shutil
import sqlite3
import struct
from pathlib import Path

import numpy as np
import pytest

from pipeline.sources.navsim.gpkg import GeoPackage, GpkgError, Reprojector, parse_gpkg_geometry
from tests.conftest import shared_data

pyproj = pytest.importorskip("pyproj", reason="pyproj (a dependency of import-navsim) is not installed")

LV = Path("us-nv-las-vegas-strip") / "9.15.1915" / "map.gpkg"


def _pts(xy: np.ndarray, bo: str) -> bytes:
    return struct.pack(bo + "I", len(xy)) + np.asarray(xy, np.float64).astype(bo.replace("<", "<f8").replace(
        ">", ">f8")).tobytes()


def wkb(kind: str, coords, *, little: bool = True, z: bool = False, ewkb: bool = False) -> bytes:
    """WKB of POINT / LINESTRING / POLYGON / MULTILINESTRING / MULTIPOLYGON (ISO codes, or EWKB flags)."""
    bo = "<" if little else ">"
    code = {"POINT": 1, "LINESTRING": 2, "POLYGON": 3, "MULTILINESTRING": 5, "MULTIPOLYGON": 6}[kind]
    if z:
        code = code | 0x80000000 if ewkb else code + 1000
    head = bytes([1 if little else 0]) + struct.pack(bo + "I", code)
    if kind == "POINT":
        return head + np.asarray(coords, np.float64).astype(bo + "f8").tobytes()
    if kind == "LINESTRING":
        return head + _pts(coords, bo)
    if kind == "POLYGON":
        return head + struct.pack(bo + "I", len(coords)) + b"".join(_pts(r, bo) for r in coords)
    sub = "LINESTRING" if kind == "MULTILINESTRING" else "POLYGON"
    return head + struct.pack(bo + "I", len(coords)) + b"".join(wkb(sub, c, little=little, z=z, ewkb=ewkb)
                                                                 for c in coords)


def gp(body: bytes, *, envelope: int = 1, little: bool = True, empty: bool = False) -> bytes:
    flags = (envelope << 1) | (1 if little else 0) | (0x10 if empty else 0)
    n = {0: 0, 1: 4, 2: 6, 3: 6, 4: 8}[envelope]
    bo = "<" if little else ">"
    return b"GP\x00" + bytes([flags]) + struct.pack(bo + "i", 4326) + struct.pack(bo + f"{n}d", *range(n)) + body


SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 0.0]])
HOLE = np.array([[0.2, 0.2], [0.4, 0.2], [0.4, 0.4], [0.2, 0.2]])


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("envelope", [0, 1, 2, 4])
def test_polygon_with_hole_any_byte_order_and_envelope(little: bool, envelope: int) -> None:
    g = parse_gpkg_geometry(gp(wkb("POLYGON", [SQUARE, HOLE], little=little), envelope=envelope, little=little))
    assert g.kind == "POLYGON" and g.dims == 2 and len(g.parts) == 1 and len(g.parts[0]) == 2
    np.testing.assert_array_equal(g.parts[0][0], SQUARE)
    np.testing.assert_array_equal(g.parts[0][1], HOLE)


def test_point_line_multi_and_z() -> None:
    p = parse_gpkg_geometry(gp(wkb("POINT", [3.0, 4.0])))
    assert p.kind == "POINT" and p.xy().tolist() == [[3.0, 4.0]]
    line_z = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    for ewkb in (False, True):
        g = parse_gpkg_geometry(gp(wkb("LINESTRING", line_z, z=True, ewkb=ewkb)))
        assert g.kind == "LINESTRING" and g.dims == 3
        np.testing.assert_array_equal(g.parts[0][0], line_z)
        np.testing.assert_array_equal(g.xy(), line_z[:, :2])
    ml = parse_gpkg_geometry(gp(wkb("MULTILINESTRING", [SQUARE[:2], SQUARE[2:]], little=False), little=False))
    assert ml.kind == "MULTILINESTRING" and len(ml.parts) == 2
    np.testing.assert_array_equal(ml.xy(1), SQUARE[2:])
    mp = parse_gpkg_geometry(gp(wkb("MULTIPOLYGON", [[SQUARE], [SQUARE + 5.0, HOLE + 5.0]], z=False)))
    assert mp.kind == "MULTIPOLYGON" and len(mp.parts) == 2 and len(mp.parts[1]) == 2
    np.testing.assert_array_equal(mp.xy(1, 1), HOLE + 5.0)
    mpz = parse_gpkg_geometry(gp(wkb("MULTIPOLYGON", [[np.c_[SQUARE, np.ones(5)]]], z=True)))
    assert mpz.dims == 3 and mpz.parts[0][0][:, 2].tolist() == [1.0] * 5
    assert parse_gpkg_geometry(gp(b"", envelope=0, empty=True)).is_empty
    assert parse_gpkg_geometry(None) is None


def test_malformed_blobs_are_one_line_errors() -> None:
    good = gp(wkb("POLYGON", [SQUARE]))
    cases = {
        b"XP" + good[2:]: "magic",
        good[:6]: "truncated geometry blob",
        good[:20]: "truncated geometry blob",
        good[:-8]: "truncated geometry blob",
        good + b"\x00": "trailing byte",
        gp(b"\x01" + struct.pack("<I", 99) + b"\x00" * 16): "unknown or unsupported WKB geometry type code 99",
        gp(b"\x01" + struct.pack("<I", 7) + struct.pack("<I", 0)): "geometry collections are not supported",
        gp(b"\x01" + struct.pack("<I", 4002)): "unknown WKB geometry type code 4002",
        gp(b"\x07" + good[40:]): "bad WKB byte order",
        b"GP\x00" + bytes([0x0E | 1]) + b"\x00" * 4: "invalid envelope indicator 7",
        gp(b"\x01" + struct.pack("<I", 2) + struct.pack("<I", 1_000_000)): "claims 1000000 points",
    }
    for blob, msg in cases.items():
        with pytest.raises(GpkgError, match=msg) as e:
            parse_gpkg_geometry(blob, "map.gpkg: layer 'x' fid 7")
        assert str(e.value).startswith("map.gpkg: layer 'x' fid 7: ") and "\n" not in str(e.value)


def test_fixture_layers_meta_and_rtree_window() -> None:
    path = shared_data("navsim_fixture") / "maps" / LV
    with GeoPackage(path) as g:
        layers = g.layers()
        assert {"lanes_polygons", "lane_connectors", "baseline_paths", "lane_groups_polygons", "intersections",
                "traffic_lights"} <= set(layers)
        assert layers["lanes_polygons"].rtree == "rtree_lanes_polygons_geom"
        assert layers["traffic_lights"].geometry_type == "POINT"
        meta = g.read_table("meta")
        assert dict(zip(meta["key"], meta["value"]))["projectedCoordSystem"] == "epsg:32611"
        assert g.srs(layers["lanes_polygons"].srs_id) == "EPSG:4326"
        full = g.read_layer("lanes_polygons")
        assert len(full) == 32 and set(full.columns) >= {"lane_group_fid", "lane_index", "left_boundary_fid"}
        rp = Reprojector("EPSG:4326", "epsg:32611")
        win_utm = (664000.0, 3996950.0, 664080.0, 3997000.0)
        part = g.read_layer("lanes_polygons", ["lane_group_fid"], window=rp.window_to_source(win_utm))
        assert 0 < len(part) < len(full) and set(part.columns) == {"lane_group_fid"}
        # every lane whose UTM box meets the window is read (the R-tree only drops true misses)
        for fid, geom in zip(full.fid, full.geometry):
            xy = rp.geometry(geom).xy()
            hits = xy[:, 0].max() >= win_utm[0] and xy[:, 0].min() <= win_utm[2] and \
                xy[:, 1].max() >= win_utm[1] and xy[:, 1].min() <= win_utm[3]
            assert not hits or fid in part.fid
        with pytest.raises(GpkgError, match="no layer 'lanes'"):
            g.read_layer("lanes")
        with pytest.raises(GpkgError, match=r"has no column\(s\) \['nope'\]"):
            g.read_layer("lanes_polygons", ["nope"])


def test_reprojection_matches_pyproj_directly() -> None:
    rp = Reprojector("EPSG:4326", "epsg:32611")
    lon, lat = np.array([-115.1779, -115.1765]), np.array([36.1035, 36.1050])
    ref = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32611", always_xy=True).transform(lon, lat)
    x, y = rp.forward(lon, lat)
    np.testing.assert_array_equal(x, ref[0])
    np.testing.assert_array_equal(y, ref[1])
    with pytest.raises(GpkgError, match="unknown CRS"):
        Reprojector("EPSG:4326", "epsg:99999999")


def test_not_a_geopackage(tmp_path: Path) -> None:
    with pytest.raises(GpkgError, match="no such GeoPackage"):
        GeoPackage(tmp_path / "none.gpkg")
    (tmp_path / "junk.gpkg").write_bytes(b"junk" * 100)
    with pytest.raises(GpkgError, match="not a readable GeoPackage"):
        GeoPackage(tmp_path / "junk.gpkg")
    db = sqlite3.connect(tmp_path / "plain.gpkg")
    db.execute("CREATE TABLE t (a)")
    db.commit()
    db.close()
    with pytest.raises(GpkgError, match="no gpkg_contents"):
        GeoPackage(tmp_path / "plain.gpkg")


def test_read_only(tmp_path: Path) -> None:
    src = shared_data("navsim_fixture") / "maps" / LV
    copy = tmp_path / "map.gpkg"
    shutil.copyfile(src, copy)
    before = copy.read_bytes()
    with GeoPackage(copy) as g:
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            g._db.execute("DELETE FROM meta")
    assert copy.read_bytes() == before


def test_window_without_rtree_and_batched_reprojection(tmp_path: Path) -> None:
    src = shared_data("navsim_fixture") / "maps" / LV
    copy = tmp_path / "map.gpkg"
    shutil.copyfile(src, copy)
    db = sqlite3.connect(copy)
    for (name,) in db.execute("SELECT name FROM sqlite_master WHERE type = 'trigger' AND name LIKE 'rtree_%'"
                              ).fetchall():
        db.execute(f'DROP TRIGGER "{name}"')
    db.execute("DROP TABLE rtree_lanes_polygons_geom")
    db.commit()
    db.close()
    rp = Reprojector("EPSG:4326", "epsg:32611")
    win = rp.window_to_source((664000.0, 3996950.0, 664080.0, 3997000.0))
    with GeoPackage(src) as a, GeoPackage(copy) as b:
        assert b.layers()["lanes_polygons"].rtree == ""
        with_rtree = a.read_layer("lanes_polygons", [], window=win)
        scanned = b.read_layer("lanes_polygons", [], window=win)
        assert set(scanned.fid) <= set(with_rtree.fid) and len(scanned) > 0  # exact boxes vs float32 R-tree boxes
        one_by_one = [rp.geometry(g) for g in with_rtree.geometry]
        for g1, g2 in zip(one_by_one, rp.geometries(with_rtree.geometry)):
            np.testing.assert_array_equal(g1.parts[0][0], g2.parts[0][0])
