"""The refiner name registry: name -> refiner class.

    refiner = get_refiner("mcts", c_puct=1.5)        # keyword arguments -> MCTSConfig
    refinement = refiner.refine(prediction, context, objectives, budget)

A registered class defines a frozen ``Config`` dataclass (its options) and takes ``config`` as
its only constructor argument; ``get_refiner(name, **kw)`` builds ``cls(cls.Config(**kw))``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from diffusearch.refiners.base import Refiner
from diffusearch.refiners.casadi_refiner import CasadiRefiner
from diffusearch.refiners.mcts.refiner import MCTSRefiner
from diffusearch.refiners.none import NoneRefiner
from diffusearch.refiners.pluto import PlutoRefiner

_REGISTRY: dict[str, type] = {
    "none": NoneRefiner,
    "mcts": MCTSRefiner,
    "casadi": CasadiRefiner,
    "pluto": PlutoRefiner,
}


def _path(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def register(name: str, cls: type, *, overwrite: bool = False) -> None:
    """Register a refiner class under ``name``.

    Raises:
        ValueError: ``name`` is taken and ``overwrite`` is False.
        TypeError: ``cls`` is not a class.
    """
    if not isinstance(cls, type):
        raise TypeError(f"register({name!r}, ...): needs a refiner class, got {cls!r}")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"refiner {name!r} is already registered ({_path(_REGISTRY[name])})")
    _REGISTRY[name] = cls


def names() -> tuple[str, ...]:
    """Registered refiner names."""
    return tuple(_REGISTRY)


def refiner_class(name: str) -> type:
    """The class registered as ``name``.

    Raises:
        KeyError: unknown name (the message lists the registered ones).
    """
    if name not in _REGISTRY:
        raise KeyError(f"unknown refiner {name!r}; registered: {', '.join(_REGISTRY)}")
    return _REGISTRY[name]


def get_refiner(name: str, **config: Any) -> Refiner:
    """Construct the refiner ``name`` with its ``Config(**config)``.

    Raises:
        KeyError: unknown refiner name.
        TypeError: an option that the refiner's ``Config`` does not have (the message lists them).
    """
    cls = refiner_class(name)
    cfg_type = getattr(cls, "Config", None)
    if cfg_type is None:
        return cls(**config)
    known = {f.name for f in dataclasses.fields(cfg_type)}
    unknown = sorted(set(config) - known)
    if unknown:
        raise TypeError(f"refiner {name!r}: unknown option(s) {unknown}; "
                        f"{cfg_type.__name__} has {sorted(known)}")
    return cls(cfg_type(**config))
