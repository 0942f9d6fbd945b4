"""Joint guided diffusion model (paper 3.1): features -> DiT denoiser -> guided sampler -> Prediction."""

from diffusearch.model.denoiser import JointModel, ModelConfig
from diffusearch.model.diffusion import DiffusionModel
from diffusearch.model.guidance import GuidanceConfig
from diffusearch.model.sampler import SamplerConfig
from diffusearch.model.scheduler import VPSchedule

__all__ = ["DiffusionModel", "GuidanceConfig", "JointModel", "ModelConfig", "SamplerConfig",
           "VPSchedule"]
