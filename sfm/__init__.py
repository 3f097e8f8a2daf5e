"""Global structure from motion on point tracks (numpy, scipy, OpenCV only).

    >>> from sfm import reconstruct
    >>> rec = reconstruct(tracks, visible, (width, height), static_weight=1 - dynamic)
    >>> rec.world_from_cam, rec.camera.fx, rec.points[rec.point_inlier], rec.status

See `sfm.pipeline` for the stages and `sfm.scene` for the data types and conventions.
"""

from sfm.errors import SfmCancelled, SfmError, SfmInputError
from sfm.pipeline import SKIPPABLE_STAGES, STAGES, PipelineOptions, reconstruct
from sfm.scene import STATUSES, Camera, Reconstruction
from sfm.track_motion import UnexplainedTrackOptions, unexplained_tracks

__all__ = [
    "reconstruct",
    "PipelineOptions",
    "Reconstruction",
    "Camera",
    "STAGES",
    "SKIPPABLE_STAGES",
    "STATUSES",
    "SfmError",
    "SfmInputError",
    "SfmCancelled",
    "UnexplainedTrackOptions",
    "unexplained_tracks",
]
