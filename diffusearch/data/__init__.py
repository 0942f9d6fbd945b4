"""Real recorded traffic (CommonRoad highD / SinD / exiD): loading, stitching, scenes, splits."""

from diffusearch.data.paths import default_data_dir

__all__ = ["default_data_dir"]
