"""DiffusionModel: the trained joint model + schedule + sampler + guidance, as one object.

``propose(scene)`` reads like paper 3.1:
1. featurize the scene (ego frame), 2. encode the scene tokens once, 3. sample the joint future
with the current states pinned, guided by the objectives' gradient inside a time window,
4. return the ego plan and the neighbours' futures in the map frame as a ``Prediction``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from diffusearch import objectives as ob
from diffusearch.model.denoiser import JointModel, ModelConfig
from diffusearch.model.guidance import GuidanceConfig, guide_x0, local_to_map_states
from diffusearch.model.sampler import SamplerConfig, sample, smoothing_projection
from diffusearch.model.scheduler import VPSchedule
from diffusearch.proposals import constant_velocity_prediction
from diffusearch.scene import features as ft
from diffusearch.types import Prediction, Scene

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
WEIGHTS_FILE = "diffusion_model.safetensors"
CONFIG_FILE = "config.json"


class DiffusionModel:
    """Joint guided diffusion proposal model (ego + up to 10 neighbours, 8 s at 10 Hz)."""

    def __init__(self, net: JointModel | None = None, schedule: VPSchedule = VPSchedule(),
                 sampler: SamplerConfig = SamplerConfig(),
                 guidance: GuidanceConfig = GuidanceConfig(), info: dict | None = None):
        self.net = (net or JointModel()).eval()
        self.schedule = schedule
        self.sampler = sampler
        self.guidance = guidance
        self.info = dict(info or {})

    # ------------------------------------------------------------------ persistence
    def save(self, directory: str | Path) -> Path:
        """Write ``diffusion_model.safetensors`` (weights + normalisation buffers) and
        ``config.json`` into ``directory``; returns the weights path."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().contiguous().clone() for k, v in self.net.state_dict().items()}
        save_file(state, str(d / WEIGHTS_FILE), metadata={"format": "pt"})
        cfg = {"model": self.net.cfg.to_dict(), "schedule": asdict(self.schedule),
               "sampler": asdict(self.sampler), "guidance": asdict(self.guidance),
               "info": self.info}
        (d / CONFIG_FILE).write_text(json.dumps(cfg, indent=2, default=float))
        return d / WEIGHTS_FILE

    @classmethod
    def from_pretrained(cls, path: str | Path | None = None) -> "DiffusionModel":
        """Load a saved model (default: the checkpoint shipped in ``diffusearch/model/weights``).

        ``path`` is a directory holding ``config.json`` + ``diffusion_model.safetensors`` or the
        safetensors file itself. Uses safetensors only (no pickle, no download). Everything is
        checked here, not at plan time: errors name the file and the field or tensor
        (FileNotFoundError for a missing file, ValueError for an unreadable, truncated or
        inconsistent one, a bad config value, or a weight tensor with NaN / inf).
        """
        where = "DiffusionModel.from_pretrained"
        p = Path(path) if path is not None else WEIGHTS_DIR
        d, wf = (p.parent, p) if p.suffix == ".safetensors" else (p, p / WEIGHTS_FILE)
        if not wf.is_file():
            raise FileNotFoundError(f"{where}: no weights file {wf}")
        cf = d / CONFIG_FILE
        if not cf.is_file():
            raise FileNotFoundError(f"{where}: no {CONFIG_FILE} in {d}")
        # 1. config.json: valid JSON, an object with a "model" section, known fields
        try:
            cfg = json.loads(cf.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{cf}: not a readable JSON file ({type(e).__name__}: {e})") from e
        if not isinstance(cfg, dict):
            raise ValueError(f"{cf}: must hold a JSON object, got a {type(cfg).__name__}")
        if "model" not in cfg:
            raise ValueError(f"{cf}: field 'model' is missing (the network sizes)")
        for k in ("model", "schedule", "sampler", "guidance", "info"):
            if k in cfg and not isinstance(cfg[k], dict):
                raise ValueError(f"{cf}: field {k!r} must be an object, got "
                                 f"{type(cfg[k]).__name__}")

        def build(kind, field, default=None):
            try:
                return kind(**cfg.get(field, default if default is not None else {}))
            except (TypeError, ValueError) as e:
                raise ValueError(f"{cf}: field {field!r}: {e}") from e

        model_cfg = build(ModelConfig, "model")
        schedule = build(VPSchedule, "schedule")
        for k in ("beta_min", "beta_max", "t_min"):
            v = getattr(schedule, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{cf}: field 'schedule.{k}' must be a finite number, got {v!r}")
        if schedule.beta_min < 0:
            raise ValueError(f"{cf}: field 'schedule.beta_min' must be >= 0, "
                             f"got {schedule.beta_min}")
        if not schedule.beta_max > 0 or schedule.beta_max < schedule.beta_min:
            raise ValueError(f"{cf}: field 'schedule.beta_max' must be > 0 and >= beta_min "
                             f"({schedule.beta_min}), got {schedule.beta_max}")
        if not 0 < schedule.t_min < 1:
            raise ValueError(f"{cf}: field 'schedule.t_min' must be in (0, 1), "
                             f"got {schedule.t_min}")
        sampler = build(SamplerConfig, "sampler")
        guidance = build(GuidanceConfig, "guidance")
        # 2. the weights: readable safetensors, matching the config, finite
        try:
            state = load_file(str(wf))
        except (SafetensorError, OSError, ValueError, RuntimeError) as e:
            raise ValueError(f"{wf}: not a readable safetensors file, truncated or corrupt "
                             f"({type(e).__name__}: {e})") from e
        for k, v in state.items():
            if v.is_floating_point() and not bool(torch.isfinite(v).all()):
                n = int((~torch.isfinite(v)).sum())
                raise ValueError(f"{wf}: tensor {k!r} has {n} NaN or inf values")
        net = JointModel(model_cfg)
        try:
            missing, unexpected = net.load_state_dict(state, strict=False)
        except RuntimeError as e:  # shape mismatches
            raise ValueError(f"{wf}: weights do not match {cf} ({e})") from e
        if missing or unexpected:
            raise ValueError(f"{wf}: weights do not match config (missing {missing[:3]}, "
                             f"unexpected {unexpected[:3]})")
        return cls(net, schedule, sampler, guidance, cfg.get("info", {}))

    # ------------------------------------------------------------------ sampling
    def sample_tensors(self, batch: dict, seed: int = 0, steps: int | None = None,
                       cost=None, guidance: GuidanceConfig | None = None,
                       deadline: float | None = None) -> torch.Tensor:
        """Joint samples in the ego frame, ``[B, K, T1, 4]`` (x, y, cos, sin), for a batch dict
        of :func:`~diffusearch.scene.features.as_torch` tensors; ``cost`` enables guidance;
        ``deadline`` (``time.perf_counter()`` time) stops the solver early (see ``sample``)."""
        net = self.net
        gen = torch.Generator().manual_seed(int(seed))
        cfg = self.sampler if steps is None else replace(self.sampler, steps=int(steps))
        gcfg = guidance or self.guidance
        with torch.inference_mode(cost is None), torch.no_grad():
            amask = batch["target_mask"][:, :, 0]
            tokens, tmask = net.encode(batch)
            current = net.normalize_target(batch["target"], batch)[:, :, 0]

            def denorm(xn):
                return net.denormalize_target(xn, batch)

            dctx = net.denoiser.context(tokens, tmask, amask)  # fixed across the steps

            def x0_fn(x_t, t):
                return net.denoiser.step(x_t, t, dctx)

            guide = None
            if cost is not None:
                origin = batch["origin"].float()
                smooth = smoothing_projection(ft.HORIZON_STEPS + 1, cfg.smooth_degree) \
                    if cfg.smooth_degree else None
                size = batch["agent_size"][:, 1: 1 + ft.PRED_NEIGHBOURS]

                def guide(x0, t):
                    if not gcfg.active(t):
                        return x0
                    return guide_x0(x0, denorm, origin, size, cost, gcfg, net.target_std, smooth)

            xn = sample(x0_fn, current, self.schedule, cfg, gen, guide, ft.HORIZON_STEPS + 1,
                        deadline=deadline)
            return net.denormalize_target(xn, batch)

    def propose(self, scene: Scene, objectives=None, guidance: bool = True, seed: int = 0,
                steps: int = 10, context=None,
                guidance_config: GuidanceConfig | None = None,
                deadline: float | None = None) -> Prediction:
        """Joint proposal for ``scene``: ego plan + up to 10 neighbours, map frame, 80 steps.

        Args:
            scene: the scene (only the past and present are read).
            objectives: ``ObjectiveSet`` for guidance (default ``ObjectiveSet.default()``).
            guidance: False samples the plain model.
            seed: RNG seed of the initial noise.
            steps: solver steps (<= 10 recommended).
            context: a prebuilt ``PlanningContext`` (else built with
                ``objectives.planning_context`` from
                ``proposals.constant_velocity_prediction``, as the Planner builds it).
            guidance_config: guidance settings for this call (default: the model's own).
            deadline: ``time.perf_counter()`` time after which no further solver step starts
                (the latest clean estimate is returned); None: all ``steps``.
        """
        # 1. features in the ego frame
        st = ft.featurize(scene, with_target=False)
        batch = ft.as_torch(ft.collate([st]))
        # 2-3. encode + sample (guided by the objectives' gradient when asked)
        gcfg = guidance_config or self.guidance
        cost = None
        if guidance and gcfg.weight > 0:
            cost = self._cost_fn(scene, st, objectives, context)
        local = self.sample_tensors(batch, seed=seed, steps=steps, cost=cost, guidance=gcfg,
                                    deadline=deadline)
        # 4. back to the map frame
        return _to_prediction(local, batch["origin"], st, scene)

    def _cost_fn(self, scene: Scene, st: ft.SceneTensors, objectives, context):
        objs = objectives if objectives is not None else ob.ObjectiveSet.default()
        if context is None:
            context = ob.planning_context(scene, constant_velocity_prediction(scene))
        loss = ob.guidance_loss(objs, context)  # float32; map->local shift in float64
        k = int(st.target_mask[1:, 0].sum())

        def cost(ego, boxes):
            return loss(ego.double(), agent_boxes=boxes[:, :k].double())

        return cost


def _slots(st: ft.SceneTensors) -> np.ndarray:
    """Indices (1..K-1) of the predicted neighbour slots that hold an agent."""
    return np.flatnonzero(st.target_mask[1:, 0]) + 1


def _to_prediction(local: torch.Tensor, origin: torch.Tensor, st: ft.SceneTensors,
                   scene: Scene) -> Prediction:
    """[1, K, T1, 4] ego-frame sample -> map-frame Prediction (ego + present neighbours)."""
    states = local_to_map_states(local.double(), origin.double(), scene.dt_s)[0].numpy()
    idx = _slots(st)
    return Prediction(ego=states[0], agents=states[idx], agent_ids=st.agent_ids[idx],
                      agent_size=st.agent_size[idx].astype(np.float64),
                      agent_type=st.agent_type[idx],
                      agent_valid=np.ones((len(idx), ft.HORIZON_STEPS), bool),
                      dt_s=scene.dt_s, source="model")
