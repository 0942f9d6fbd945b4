"""The refiner name registry: name -> refiner class.

    refiner = get_refiner("mcts", c_puct=1.5)        # keyword arguments -> MCTSConfig
    refiner = get_refiner("mcts", MCTSConfig(c_puct=1.5))   # or the Config itself (or a dict)
    refinement = refiner.refine(prediction, context, objectives, budget)

A registered class defines a frozen ``Config`` dataclass (its options, with ``validate()``) and
takes it as its constructor argument (:mod:`.base`: ``cls(config=None, **overrides)``);
``get_refiner(name, config, **kw)`` builds every refiner the same way: ``cls(cls.Config(**kw))``
from a dict, ``cls(dataclasses.replace(config, **kw))`` from a ``Config`` instance.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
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


def get_refiner(name: str, config: Mapping[str, Any] | Any | None = None, /,
                **options: Any) -> Refiner:
    """Construct the refiner ``name`` from its ``Config``.

    Args:
        name: a registered name.
        config: None (the defaults), a dict of ``Config`` fields, or a ``Config`` instance.
        options: ``Config`` fields (override those of ``config``).
    Raises:
        KeyError: unknown refiner name.
        TypeError: an option that the refiner's ``Config`` does not have (the message lists
            them), or a ``config`` that is neither a dict nor the refiner's ``Config``.
    """
    cls = refiner_class(name)
    cfg_type = getattr(cls, "Config", None)
    if cfg_type is None:
        if config is not None and not isinstance(config, Mapping):
            raise TypeError(f"refiner {name!r} has no Config class; pass its options as a dict")
        return cls(**{**(config or {}), **options})
    if config is None or isinstance(config, Mapping):
        base, fields = None, {**(config or {}), **options}
    elif isinstance(config, cfg_type):
        base, fields = config, options
    else:
        raise TypeError(f"refiner {name!r}: config must be a dict or a {cfg_type.__name__}, "
                        f"got {type(config).__name__}")
    known = {f.name for f in dataclasses.fields(cfg_type)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise TypeError(f"refiner {name!r}: unknown option(s) {unknown}; "
                        f"{cfg_type.__name__} has {sorted(known)}")
    if base is None:
        return cls(cfg_type(**fields))
    return cls(dataclasses.replace(base, **fields) if fields else base)
