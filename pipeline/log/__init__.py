"""Read and write driving logs in **dawam log layout v1** (MCAP, Foxglove well-known schemas).

One MCAP file holds one :class:`~pipeline.types.LogSegment`. The layout is specified in ``docs/log_format.md``;
in short:

* ``/tf`` (foxglove.FrameTransform): ``map → base_link`` ego pose at every pose time; ``/tf_static`` carries the
  camera extrinsic ``base_link → cam_front`` once (the reader accepts it on either topic).
* ``/markers/annotations`` (foxglove.SceneUpdate): complete-state agent snapshots, one cube per entity.
* ``/map/drivable_area``, ``/map/lanes``, ``/map/crosswalks`` (foxglove.SceneUpdate): the vector map, once at t0,
  at the source's heights where it has them (read back), else at the nearest ego pose's height (display only);
  drivable areas also as filled triangles.
* ``/cam_front/image_rect_compressed`` (foxglove.CompressedImage, JPEG) and ``/cam_front/camera_info``
  (foxglove.CameraCalibration).
* ``/planning/driving_command``: custom JSON-schema ``dawam.DrivingCommand``.
* ``/odom`` (foxglove.Odometry) and ``/markers/ego`` (the ego's box, frame-locked to ``base_link``): written for
  Foxglove users; the reader checks only their schema names.
* metadata record ``dawam.log_info``.

:func:`~pipeline.log.write.write_log` writes protobuf messages in zstd chunks, atomically and
byte-deterministically. :func:`~pipeline.log.read.read_log`
accepts protobuf or json message encodings and zstd/lz4/uncompressed chunks, validates the layout and raises
:class:`LogValidationError` listing every problem found (file, topic, log time, what is wrong).

Yaw goes through a yaw-only quaternion ``(0, 0, sin(yaw/2), cos(yaw/2))`` and comes back as
``2·atan2(z, w)``: equal to the input within ~1e-15 rad for yaw in (-2π, 2π], congruent mod 2π otherwise.
Positions, box sizes, polygons and velocities are float64 and round-trip bit-exactly.
"""
from __future__ import annotations

from pipeline.log.layout import LOG_INFO_NAME
from pipeline.log.read import read_log, read_log_camera
from pipeline.log.validate import LogProblem, LogValidationError
from pipeline.log.write import write_log

__all__ = ["LOG_INFO_NAME", "LogProblem", "LogValidationError", "read_log", "read_log_camera", "write_log"]
