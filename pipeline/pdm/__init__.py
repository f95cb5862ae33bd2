"""NAVSIM-faithful PDM factor labels (PDMS v1.1 and EPDMS v2), vectorised over candidates. See docs/labels.md."""

from pipeline.pdm.context import ReferenceInfo, SceneContext, build_context
from pipeline.pdm.score import LabelCol, Labels, score, score_scene_file

__all__ = ["LabelCol", "Labels", "ReferenceInfo", "SceneContext", "build_context", "score", "score_scene_file"]
