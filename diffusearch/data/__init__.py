"""Real recorded traffic (CommonRoad highD / SinD / exiD): loading, stitching, scenes, splits.

Data flow: CommonRoad 2020a XML -> :func:`load_file` / :func:`load_recordings` (time-base
repair, 10 Hz, stitched per recording, cached) -> :func:`draw_scenes` / :func:`load_scenes`
(ego = a recorded vehicle, its future = the expert) -> :class:`~diffusearch.types.Scene`.
"""

from diffusearch.data.errors import ScenarioFormatError
from diffusearch.data.loader import Failure, LoadResult, load_file, load_recordings
from diffusearch.data.paths import default_data_dir
from diffusearch.data.scenes import draw_scenes, load_scenes
from diffusearch.data.splits import split_of
from diffusearch.data.stitch import PackedRecording

__all__ = [
    "Failure", "LoadResult", "PackedRecording", "ScenarioFormatError", "default_data_dir",
    "draw_scenes", "load_file", "load_recordings", "load_scenes", "split_of",
]
