"""Image rendering shared by the synthetic generator and importers (pinhole front camera)."""

from pipeline.render.camera import FrontRenderer, default_camera, render_front_view, render_log_camera

__all__ = ["FrontRenderer", "default_camera", "render_front_view", "render_log_camera"]
