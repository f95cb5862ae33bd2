"""A read-only GeoPackage reader on ``sqlite3`` + numpy + pyproj (no GDAL, shapely or geopandas).

* :class:`GeoPackage` opens a ``.gpkg`` with the sqlite URI ``mode=ro`` (the file is never written), lists its layers
  (``gpkg_contents`` + ``gpkg_geometry_columns``), reads a layer's attribute columns and geometries, optionally only the
  features whose R-tree box (``rtree_<layer>_<geom>``, GeoPackage's spatial-index extension) intersects a window, and
  reads attribute tables such as nuPlan's ``meta``.
* :func:`parse_gpkg_geometry` parses one GeoPackage geometry blob: the ``GP`` header (version, flags with the
  envelope type, byte order and the empty bit, srs id, envelope) and the WKB that follows it — Point, LineString,
  Polygon, MultiPoint, MultiLineString, MultiPolygon, 2-D, Z, M and ZM (ISO ``+1000/+2000/+3000`` codes and the EWKB
  high-bit flags) — into float64 numpy arrays.
* :class:`Reprojector` maps lon/lat (EPSG:4326) to a projected CRS with ``pyproj.Transformer.from_crs(...,
  always_xy=True)``, so arrays are always ``(x = easting/lon, y = northing/lat)``.

Every failure is a :class:`GpkgError`, one line naming the file, the layer, the feature id and what is wrong.
"""

from __future__ import annotations

import sqlite3
import struct
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

__all__ = ["GEOMETRY_KINDS", "GeoPackage", "Geometry", "GpkgError", "Layer", "LayerInfo", "Reprojector",
           "parse_gpkg_geometry"]


class GpkgError(ValueError):
    """A GeoPackage problem (missing file, layer, column or meta key, malformed geometry blob, unknown CRS)."""


GEOMETRY_KINDS: Final[dict[int, str]] = {
    1: "POINT", 2: "LINESTRING", 3: "POLYGON", 4: "MULTIPOINT", 5: "MULTILINESTRING", 6: "MULTIPOLYGON",
}
_ENVELOPE_DOUBLES: Final[dict[int, int]] = {0: 0, 1: 4, 2: 6, 3: 6, 4: 8}


@dataclass(frozen=True)
class Geometry:
    """A parsed geometry.

    Attributes:
        kind: one of :data:`GEOMETRY_KINDS`' values.
        parts: one entry per member (one for single geometries). A member is a tuple of float64 arrays ``(n, D)``:
            the rings of a polygon (exterior first, closed as stored), the one line of a linestring, the one ``(1, D)``
            point of a point. Empty geometries have no parts.
        dims: coordinate dimension D (2, 3 for Z or M, 4 for ZM); columns are x, y[, z][, m].
    """

    kind: str
    parts: tuple[tuple[np.ndarray, ...], ...]
    dims: int = 2

    @property
    def is_empty(self) -> bool:
        return not self.parts

    def xy(self, part: int = 0, ring: int = 0) -> np.ndarray:
        """``(n, 2)`` x, y of one ring / line / point (the exterior ring of the first polygon by default)."""
        return self.parts[part][ring][:, :2]

    def map_xy(self, fn: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]) -> Geometry:
        """A copy with ``(x, y) -> fn(x, y)`` applied to every coordinate (z/m kept), in one vectorised call."""
        arrays = [a for part in self.parts for a in part]
        if not arrays:
            return self
        allc = np.concatenate(arrays, axis=0)
        x, y = fn(allc[:, 0], allc[:, 1])
        allc = allc.copy()
        allc[:, 0], allc[:, 1] = x, y
        out, k = [], 0
        for part in self.parts:
            rings = []
            for a in part:
                rings.append(allc[k : k + len(a)])
                k += len(a)
            out.append(tuple(rings))
        return Geometry(self.kind, tuple(out), self.dims)


class _Reader:
    """Bounds-checked reads from a WKB byte string."""

    def __init__(self, data: bytes, pos: int, where: str):
        self.data, self.pos, self.where = data, pos, where

    def take(self, n: int, what: str) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise GpkgError(f"{self.where}: truncated geometry blob ({what} needs {n} byte(s) at offset {self.pos}, "
                            f"blob has {len(self.data)})")
        b = self.data[self.pos : self.pos + n]
        self.pos += n
        return b

    def uint32(self, little: bool, what: str) -> int:
        return int(struct.unpack("<I" if little else ">I", self.take(4, what))[0])

    def doubles(self, n: int, little: bool, what: str) -> np.ndarray:
        return np.frombuffer(self.take(8 * n, what), dtype="<f8" if little else ">f8").astype(np.float64)


def _wkb_type(code: int, where: str) -> tuple[int, int]:
    """WKB type code -> (base type 1..6, dims)."""
    has_z = bool(code & 0x80000000)
    has_m = bool(code & 0x40000000)
    code &= 0x0FFFFFFF  # EWKB flags (and SRID bit) off
    base, iso = code % 1000, code // 1000
    if iso == 1:
        has_z = True
    elif iso == 2:
        has_m = True
    elif iso == 3:
        has_z = has_m = True
    elif iso != 0:
        raise GpkgError(f"{where}: unknown WKB geometry type code {code}")
    if base not in GEOMETRY_KINDS:
        raise GpkgError(f"{where}: unknown or unsupported WKB geometry type code {code}"
                        + (" (geometry collections are not supported)" if base == 7 else ""))
    return base, 2 + has_z + has_m


def _read_wkb(r: _Reader, expect: int | None = None) -> tuple[int, tuple[tuple[np.ndarray, ...], ...], int]:
    bo = r.take(1, "byte order")[0]
    if bo not in (0, 1):
        raise GpkgError(f"{r.where}: bad WKB byte order {bo} at offset {r.pos - 1}")
    little = bo == 1
    raw = r.uint32(little, "geometry type")
    if raw & 0x20000000:  # EWKB SRID
        r.take(4, "EWKB srid")
    base, dims = _wkb_type(raw, r.where)
    if expect is not None and base != expect:
        raise GpkgError(f"{r.where}: a multi-geometry member is {GEOMETRY_KINDS[base]}, "
                        f"expected {GEOMETRY_KINDS[expect]}")

    def points(what: str) -> np.ndarray:
        n = r.uint32(little, f"{what} point count")
        if n * 8 * dims > len(r.data) - r.pos:
            raise GpkgError(f"{r.where}: truncated geometry blob ({what} claims {n} points, "
                            f"{len(r.data) - r.pos} byte(s) left)")
        return r.doubles(n * dims, little, what).reshape(n, dims)

    if base == 1:
        pt = r.doubles(dims, little, "point").reshape(1, dims)
        return base, (() if np.all(np.isnan(pt)) else ((pt,),)), dims
    if base == 2:
        line = points("linestring")
        return base, ((line,),) if len(line) else (), dims
    if base == 3:
        nr = r.uint32(little, "ring count")
        rings = tuple(points(f"ring {i}") for i in range(nr))
        return base, ((rings,) if rings else ()), dims
    n = r.uint32(little, "member count")
    parts: list[tuple[np.ndarray, ...]] = []
    for _ in range(n):
        _, sub, _d = _read_wkb(r, expect=base - 3)
        parts.extend(sub)
    return base, tuple(parts), dims


def parse_gpkg_geometry(blob: bytes | memoryview | None, where: str = "<blob>") -> Geometry | None:
    """Parse a GeoPackage geometry blob (``None`` for SQL NULL).

    Raises:
        GpkgError: bad magic or version, reserved envelope code, truncated header / envelope / WKB, unknown geometry
            type, trailing bytes.
    """
    if blob is None:
        return None
    data = bytes(blob)
    if len(data) < 8:
        raise GpkgError(f"{where}: truncated geometry blob ({len(data)} byte(s), the GeoPackage header needs 8)")
    if data[:2] != b"GP":
        raise GpkgError(f"{where}: not a GeoPackage geometry blob (magic {data[:2]!r}, expected b'GP')")
    if data[2] != 0:
        raise GpkgError(f"{where}: unsupported GeoPackage geometry version {data[2]}")
    flags = data[3]
    env = (flags >> 1) & 0x07
    if env not in _ENVELOPE_DOUBLES:
        raise GpkgError(f"{where}: invalid envelope indicator {env} in flags 0x{flags:02x}")
    if flags & 0x20:
        raise GpkgError(f"{where}: extended (non-standard) GeoPackage geometry types are not supported")
    pos = 8 + 8 * _ENVELOPE_DOUBLES[env]
    if len(data) < pos:
        raise GpkgError(f"{where}: truncated geometry blob (header + envelope need {pos} bytes, blob has {len(data)})")
    empty = bool(flags & 0x10)
    if empty and len(data) == pos:
        return Geometry("EMPTY", ())
    r = _Reader(data, pos, where)
    base, parts, dims = _read_wkb(r)
    if r.pos != len(data):
        raise GpkgError(f"{where}: {len(data) - r.pos} trailing byte(s) after the WKB geometry")
    return Geometry(GEOMETRY_KINDS[base], () if empty else parts, dims)


@dataclass(frozen=True)
class LayerInfo:
    """One feature layer: table name, geometry column, declared geometry type, srs id, R-tree table if any."""

    name: str
    geometry_column: str
    geometry_type: str
    srs_id: int
    rtree: str


@dataclass(frozen=True)
class Layer:
    """Features of one layer: ``fid`` (F,) int64, attribute ``columns`` (name -> list of F values), ``geometry`` (F)."""

    name: str
    fid: np.ndarray
    columns: dict[str, list[Any]]
    geometry: tuple[Geometry | None, ...]

    def __len__(self) -> int:
        return int(self.fid.shape[0])

    def column(self, name: str) -> list[Any]:
        if name not in self.columns:
            raise GpkgError(f"layer '{self.name}': no column '{name}' (has {sorted(self.columns)})")
        return self.columns[name]


def _quote(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


class GeoPackage:
    """A read-only GeoPackage (``sqlite3`` URI ``mode=ro``). Use as a context manager or call :meth:`close`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise GpkgError(f"{self.path}: no such GeoPackage file")
        try:
            self._db = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True, check_same_thread=False)
            names = {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        except sqlite3.DatabaseError as e:
            raise GpkgError(f"{self.path}: not a readable GeoPackage ({e})") from None
        if "gpkg_contents" not in names:
            raise GpkgError(f"{self.path}: not a GeoPackage (no gpkg_contents table)")
        self._tables = names
        self._layers: dict[str, LayerInfo] = {}
        geom_cols = {}
        if "gpkg_geometry_columns" in names:
            for t, col, gtype, srs in self._db.execute(
                    "SELECT table_name, column_name, geometry_type_name, srs_id FROM gpkg_geometry_columns"):
                geom_cols[t] = (col, str(gtype).upper(), int(srs))
        for (t, dtype) in self._db.execute("SELECT table_name, data_type FROM gpkg_contents"):
            if dtype == "features" and t in geom_cols:
                col, gtype, srs = geom_cols[t]
                rt = f"rtree_{t}_{col}"
                self._layers[t] = LayerInfo(t, col, gtype, srs, rt if rt in names else "")
        self._attribute_tables = sorted(
            t for (t, dtype) in self._db.execute("SELECT table_name, data_type FROM gpkg_contents")
            if dtype == "attributes")

    def __enter__(self) -> GeoPackage:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._db.close()

    def layers(self) -> dict[str, LayerInfo]:
        """Feature layers by name."""
        return dict(self._layers)

    def has_table(self, name: str) -> bool:
        return name in self._tables

    def layer_info(self, name: str) -> LayerInfo:
        if name not in self._layers:
            raise GpkgError(f"{self.path}: no layer '{name}' (has {sorted(self._layers)})")
        return self._layers[name]

    def srs(self, srs_id: int) -> str:
        """``"EPSG:<code>"`` of an srs id (``gpkg_spatial_ref_sys``)."""
        row = self._db.execute("SELECT organization, organization_coordsys_id FROM gpkg_spatial_ref_sys "
                               "WHERE srs_id = ?", (srs_id,)).fetchone()
        if row is None or str(row[0]).upper() != "EPSG":
            raise GpkgError(f"{self.path}: srs_id {srs_id} is not an EPSG code in gpkg_spatial_ref_sys ({row})")
        return f"EPSG:{int(row[1])}"

    def columns(self, table: str) -> list[str]:
        if table not in self._tables:
            raise GpkgError(f"{self.path}: no table '{table}'")
        return [r[1] for r in self._db.execute(f"PRAGMA table_info({_quote(table)})")]

    def read_table(self, table: str, columns: Sequence[str] | None = None) -> dict[str, list[Any]]:
        """Every row of a table (e.g. nuPlan's ``meta``, or a layer's attribute columns without its geometry) as
        column -> values."""
        have = self.columns(table)
        cols = list(have if columns is None else columns)
        missing = [c for c in cols if c not in have]
        if missing:
            raise GpkgError(f"{self.path}: table '{table}' has no column(s) {missing} (has {have})")
        rows = self._db.execute(f"SELECT {', '.join(map(_quote, cols))} FROM {_quote(table)}").fetchall()
        return {c: [r[i] for r in rows] for i, c in enumerate(cols)}

    def read_layer(self, name: str, columns: Sequence[str] | None = None,
                   window: tuple[float, float, float, float] | None = None,
                   match: tuple[str, Collection[Any]] | None = None) -> Layer:
        """Features of layer ``name``, ordered by fid.

        Args:
            columns: attribute columns to read (all but the geometry when None); a missing one is an error.
            window: ``(xmin, ymin, xmax, ymax)`` in the layer's CRS; only features whose R-tree box intersects it are
                read. Without an R-tree table every feature is read and filtered by its own coordinates' box.
            match: ``(column, values)``: only features whose ``column`` is in ``values`` (e.g. the baseline paths of
                some lanes); combined with ``window`` by OR (a feature matching either is read).
        """
        info = self.layer_info(name)
        have = self.columns(name)
        pk = next((r[1] for r in self._db.execute(f"PRAGMA table_info({_quote(name)})") if r[5]), "fid")
        want = [c for c in have if c not in (info.geometry_column, pk)] if columns is None else list(columns)
        missing = [c for c in want if c not in have]
        if missing:
            raise GpkgError(f"{self.path}: layer '{name}' has no column(s) {missing} (has {have})")
        sel = ", ".join([_quote(pk), _quote(info.geometry_column), *map(_quote, want)])
        if match is not None and match[0] not in have:
            raise GpkgError(f"{self.path}: layer '{name}' has no column '{match[0]}' (has {have})")
        base = f"SELECT {sel} FROM {_quote(name)}"
        rows_by_pk: dict[int, tuple[Any, ...]] = {}
        if window is None and match is None:
            rows_by_pk = {r[0]: r for r in self._db.execute(base)}
        if window is not None:
            if info.rtree:  # R-tree boxes are float32 rounded outwards: every candidate is kept
                sql = (f"{base} WHERE {_quote(pk)} IN (SELECT id FROM {_quote(info.rtree)} WHERE maxx >= ? AND "
                       "minx <= ? AND maxy >= ? AND miny <= ?)")
                rows_by_pk.update((r[0], r) for r in self._db.execute(sql, (window[0], window[2], window[1],
                                                                              window[3])))
            else:
                for r in self._db.execute(base):
                    g = parse_gpkg_geometry(r[1], f"{self.path}: layer '{name}' fid {r[0]}")
                    if g is not None and _box_hits(g, window):
                        rows_by_pk[r[0]] = r
        if match is not None:
            values = sorted({v for v in match[1] if v is not None}, key=str)
            for i in range(0, len(values), 500):
                chunk = values[i : i + 500]
                sql = f"{base} WHERE {_quote(match[0])} IN ({', '.join('?' * len(chunk))})"
                rows_by_pk.update((r[0], r) for r in self._db.execute(sql, chunk))
        rows = [rows_by_pk[k] for k in sorted(rows_by_pk)]
        geoms = [parse_gpkg_geometry(r[1], f"{self.path}: layer '{name}' fid {r[0]}") for r in rows]
        return Layer(name=name, fid=np.array([int(r[0]) for r in rows], np.int64),
                     columns={c: [r[2 + i] for r in rows] for i, c in enumerate(want)}, geometry=tuple(geoms))


def _box_hits(g: Geometry, window: tuple[float, float, float, float]) -> bool:
    if g.is_empty:
        return False
    allc = np.concatenate([a[:, :2] for part in g.parts for a in part], axis=0)
    lo, hi = allc.min(axis=0), allc.max(axis=0)
    return bool(hi[0] >= window[0] and lo[0] <= window[2] and hi[1] >= window[1] and lo[1] <= window[3])


class Reprojector:
    """lon/lat (or any source CRS) -> a projected CRS, x/y order always (``always_xy=True``)."""

    def __init__(self, source_crs: str, target_crs: str):
        try:
            from pyproj import Transformer
            from pyproj.exceptions import CRSError
        except ImportError as e:  # pragma: no cover - pyproj is a dependency
            raise GpkgError(f"reprojecting map coordinates needs pyproj ({e})") from None
        try:
            self._fwd = Transformer.from_crs(source_crs, target_crs, always_xy=True)
            self._inv = Transformer.from_crs(target_crs, source_crs, always_xy=True)
        except CRSError as e:
            raise GpkgError(f"unknown CRS {source_crs!r} -> {target_crs!r} ({e})") from None
        self.source_crs, self.target_crs = source_crs, target_crs

    def forward(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ex, ny = self._fwd.transform(np.asarray(x, np.float64), np.asarray(y, np.float64))
        return np.asarray(ex, np.float64), np.asarray(ny, np.float64)

    def geometry(self, g: Geometry | None) -> Geometry | None:
        return None if g is None else g.map_xy(self.forward)

    def geometries(self, geoms: Sequence[Geometry | None]) -> tuple[Geometry | None, ...]:
        """:meth:`geometry` of many, with one transformer call for all their coordinates."""
        arrays = [a for g in geoms if g is not None for part in g.parts for a in part]
        if not arrays:
            return tuple(geoms)
        allc = np.concatenate([a[:, :2] for a in arrays], axis=0)
        x, y = self.forward(allc[:, 0], allc[:, 1])
        xy = np.stack([x, y], axis=1)
        out: list[Geometry | None] = []
        k = 0
        for g in geoms:
            if g is None:
                out.append(None)
                continue
            parts = []
            for part in g.parts:
                rings = []
                for a in part:
                    b = a.copy()
                    b[:, :2] = xy[k : k + len(a)]
                    k += len(a)
                    rings.append(b)
                parts.append(tuple(rings))
            out.append(Geometry(g.kind, tuple(parts), g.dims))
        return tuple(out)

    def window_to_source(self, window: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """A target-CRS box -> a source-CRS box that contains it (edges densified), padded by 1e-6 of its size."""
        xmin, ymin, xmax, ymax = self._inv.transform_bounds(*window, densify_pts=21)
        pad_x, pad_y = 1e-6 * max(xmax - xmin, 1e-6), 1e-6 * max(ymax - ymin, 1e-6)
        return xmin - pad_x, ymin - pad_y, xmax + pad_x, ymax + pad_y
