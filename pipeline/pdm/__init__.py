"""NAVSIM-faithful PDM factor labels (PDMS v1.1 and EPDMS v2), vectorised over candidates. See docs/labels.md.

Modules, in dependency order (no cycles): ``simulate`` / ``geometry`` / ``collision`` / ``metrics`` (pure array
code) ← ``context`` (per-scene precomputation) ← ``evaluate`` (factors of simulated states) ← ``reference``
(NAVSIM's PDM-Closed, the EP reference) ← ``score`` (public entry points); ``labels`` holds the column schema.
"""

from pipeline.pdm.context import ReferenceInfo, SceneContext
from pipeline.pdm.labels import LabelCol, Labels
from pipeline.pdm.score import build_context, label_scenes, score, score_scene_file

__all__ = ["LabelCol", "Labels", "ReferenceInfo", "SceneContext", "build_context", "label_scenes", "score",
           "score_scene_file"]
