"""datap's torch-free runtime: video in, camera poses, intrinsics, labelled tracks and the
scene's points out.

    >>> from runtime import Pipeline, PipelineOptions
    >>> result = Pipeline(PipelineOptions(threads=2)).run("clip.mp4")
    >>> result.world_from_cam, result.intrinsics, result.is_dynamic, result.points
    >>> result.save("clip_datap/")

`Pipeline`, `PipelineOptions`, `Result` and `InputError` are loaded on first use, so that
importing a submodule (e.g. `runtime.video`) stays cheap.
"""

__all__ = ["Pipeline", "PipelineOptions", "Result", "InputError"]


def __getattr__(name: str):
    if name in ("Pipeline", "PipelineOptions"):
        from . import pipeline

        return getattr(pipeline, name)
    if name == "Result":
        from .results import Result

        return Result
    if name == "InputError":
        from .video import InputError

        return InputError
    raise AttributeError(f"module 'runtime' has no attribute {name!r}")
