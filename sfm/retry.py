"""A second run with relaxed pair thresholds for a reconstruction that found no usable path.

Where a mover hides most of the background, or the camera's translation is small against
the scene depth, the default view-graph thresholds leave too few verified pairs with
parallax: the run ends rotation-only or registers part of the clip. Relaxing them for every
clip trades as many good paths as it rescues (docs/benchmarks.md, twenty-second and
twenty-third sessions); relaxing them only for a run that already failed leaves every
successful run as it was.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the pipeline imports this module
    from sfm.pipeline import PipelineOptions
    from sfm.scene import Reconstruction

__all__ = ["RetryOptions", "needs_retry", "registered_fraction", "relaxed_options",
           "retry_is_better"]


@dataclass
class RetryOptions:
    """When a run is tried again, with which thresholds, and when the retry is kept."""

    enabled: bool = True
    #: a run ending rotation-only, or registering fewer than this fraction of the frames,
    #: is tried again; the retry is kept when it registers at least this fraction with a
    #: camera path (status 'ok'). 0.8 is where issue 8 counts a run as failed.
    min_registered_fraction: float = 0.8
    #: RelativePoseOptions.min_parallax_px of the retry (default run: 1.5)
    min_parallax_px: float = 1.0
    #: ViewGraphOptions.min_covisible_tracks of the retry (default run: 30)
    min_covisible_tracks: int = 15
    #: ViewGraphFilterOptions.min_inliers of the retry (default run: 30)
    min_inliers: int = 15


def registered_fraction(rec: Reconstruction) -> float:
    """Registered frames over all frames of a reconstruction."""
    return float(rec.registered.sum()) / max(rec.num_frames, 1)


def needs_retry(rec: Reconstruction | None, opts: RetryOptions) -> bool:
    """True when the run gave no camera path worth keeping: no reconstruction (None),
    rotation-only, or too few frames registered; a static camera is an answer, not a
    failure."""
    if not opts.enabled:
        return False
    if rec is None or rec.status == "pure_rotation":
        return True
    return rec.status == "ok" and registered_fraction(rec) < opts.min_registered_fraction


def retry_is_better(retry: Reconstruction, opts: RetryOptions) -> bool:
    """True when the retry gives what the first run did not: a camera path over at least
    the fraction of frames."""
    return retry.status == "ok" and registered_fraction(retry) >= opts.min_registered_fraction


def relaxed_options(opts: PipelineOptions) -> PipelineOptions:
    """The pipeline options of the retry: opts with the view-graph thresholds relaxed and
    no further retry."""
    retry = opts.retry
    view_graph = replace(opts.view_graph, min_covisible_tracks=retry.min_covisible_tracks,
                         relative_pose=replace(opts.view_graph.relative_pose,
                                               min_parallax_px=retry.min_parallax_px))
    return replace(opts, view_graph=view_graph,
                   view_graph_filter=replace(opts.view_graph_filter,
                                             min_inliers=retry.min_inliers),
                   retry=replace(retry, enabled=False))
