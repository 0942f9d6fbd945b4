"""Scene processing: ego-centric model features (``features``)."""

from diffusearch.scene.features import SceneTensors, collate, featurize

__all__ = ["SceneTensors", "collate", "featurize"]
