"""NAVSIM / OpenScene import (docs/navsim.md).

* :mod:`.pickles`: restricted unpickling of the untrusted log pickles.
* :mod:`.gpkg`: a read-only GeoPackage reader (sqlite3, own WKB parser, pyproj reprojection).
* :mod:`.nuplan_map`: nuPlan map layers and the lane / roadblock graph, cached per location and version.
* :mod:`.openscene`: one OpenScene log -> :class:`~pipeline.types.LogSegment` + its NAVSIM scenes.
"""

from __future__ import annotations

from pipeline.sources.navsim.openscene import (
    NavsimImportError,
    NavsimLog,
    NavsimScene,
    SceneFilter,
    import_openscene_log,
    read_scene_filter,
)

__all__ = ["NavsimImportError", "NavsimLog", "NavsimScene", "SceneFilter", "import_openscene_log",
           "read_scene_filter"]
