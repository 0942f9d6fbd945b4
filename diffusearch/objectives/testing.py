"""The objective contract checks, runnable on any registered term (a user's included)::

    from diffusearch.objectives import testing
    testing.check("over_speed")   # AssertionError naming the failing check, else the checks run

World: a straight two-lane road along +x (lanes at y = 0 and y = 3.5 m, 3.5 m wide, limit
15 m/s), the ego at the origin driving 10 m/s in lane 1; ``CTX_FREE`` has traffic far away,
``CTX_BUSY`` a stopped car 50 m ahead in the ego lane. ``IDEAL`` is lane-centred at 10 m/s;
:func:`violations` holds one trajectory per kind of violation (colliding, off-centre, off-road,
slow, jerky, fast).
"""

from __future__ import annotations

import functools

import numpy as np
import shapely
import torch

from diffusearch.objectives.compile import breakdown, casadi_breakdown, guidance_loss, mcts_reward
from diffusearch.objectives.context import planning_context
from diffusearch.objectives.registry import Backend, ObjectiveSet, get
from diffusearch.types import Lane, Map, Prediction, Scene, Tracks

T = 80  # steps of the test trajectories

# every check, in the order check() runs them
CHECKS: tuple[str, ...] = ("zero_on_ideal", "positive_on_violation", "finite_nonnegative",
                           "batch_consistent", "guidance_matches_reward", "gradient",
                           "rejects_nonfinite", "casadi_parity")

# the violation the contract uses for each built-in term (others: the first one that violates)
BUILTIN_VIOLATION = {"collision": "colliding", "drivable": "off_road", "progress": "slow",
                     "comfort": "jerky", "route_keeping": "off_centre",
                     "driving_direction": "wrong_way"}


# ----------------------------------------------------------------------------- tiny world
def _road() -> Map:
    lanes = {}
    xs = np.linspace(-60, 400, 47)
    for k in (0, 1):
        c = np.c_[xs, np.full_like(xs, 3.5 * k)]
        lanes[k + 1] = Lane(id=k + 1, centerline=c, left=c + [0, 1.75], right=c - [0, 1.75],
                            speed_limit_mps=15.0)
    area = shapely.union_all([ln.polygon() for ln in lanes.values()])
    return Map(lanes=lanes, drivable_area=area)


def _tracks(states: np.ndarray) -> Tracks:
    n, t = states.shape[:2]
    return Tracks(ids=np.arange(n) + 1, x=states[..., 0], y=states[..., 1], heading=states[..., 2],
                  speed=states[..., 3], vx=states[..., 3] * np.cos(states[..., 2]),
                  vy=states[..., 3] * np.sin(states[..., 2]), length=np.full(n, 4.7),
                  width=np.full(n, 1.9), agent_type=np.zeros(n, np.int8),
                  valid=np.ones((n, t), bool))


def line(x0: float, y0: float, v: float, steps: int, start: int = 0) -> np.ndarray:
    """States ``[steps, 4]`` along +x at constant speed ``v`` from step ``start`` (0.1 s)."""
    k = np.arange(start, start + steps) * 0.1
    return np.stack([x0 + v * k, np.full(steps, y0), np.zeros(steps), np.full(steps, v)], -1)


def context(agent_starts):
    """Context of the ego scene with agents ``(x0, y0, v)`` predicted at constant velocity."""
    hist = 21
    ego = _tracks(line(-20.0, 0.0, 10.0, hist + T)[None])
    ag = _tracks(np.stack([line(x - 20 / 10 * v, y, v, hist + T) for x, y, v in agent_starts]))
    scene = Scene(map=_map(), agents=ag, ego=ego, current=hist - 1, route=(1,))
    scene.validate()
    fut = ag.window(hist, hist + T)
    pred = Prediction(ego=ego.window(hist, hist + T).states()[0], agents=fut.states(),
                      agent_ids=fut.ids, agent_size=np.c_[fut.length, fut.width],
                      agent_type=fut.agent_type, agent_valid=fut.valid)
    return planning_context(scene, pred)


@functools.lru_cache(maxsize=1)
def _map() -> Map:
    return _road()


def _smooth_offset(dy: float, ramp_s: float = 3.0) -> np.ndarray:
    u = np.clip(np.arange(1, T + 1) * 0.1 / ramp_s, 0, 1)
    return dy * u * u * (3 - 2 * u)


IDEAL = line(0.0, 0.0, 10.0, T, start=1)  # lane-centred, 10 m/s in the band [7.5, 15], no jerk


@functools.lru_cache(maxsize=1)
def contexts() -> tuple:
    """``(CTX_FREE, CTX_BUSY)``, built once."""
    return (context([(-60.0, 3.5, 10.0), (300.0, 0.0, 10.0)]),
            context([(-60.0, 3.5, 10.0), (50.0, 0.0, 0.0)]))


@functools.lru_cache(maxsize=1)
def violations() -> dict:
    """{kind: (context, trajectory [T, 4])}: one trajectory per kind of violation."""
    free, busy = contexts()
    k = np.arange(1, T + 1) * 0.1
    off_centre, off_road, jerky = IDEAL.copy(), IDEAL.copy(), IDEAL.copy()
    wrong_way = line(0.0, 0.0, -10.0, T, start=1)  # along -x in lane 1 (driven towards +x)
    wrong_way[:, 2:] = [np.pi, 10.0]
    off_centre[:, 1] += _smooth_offset(1.2)
    off_road[:, 1] -= _smooth_offset(3.5)  # ends 3.5 m right of lane 1: outside the road
    jerky[:, 0] += 0.3 * np.sin(2 * np.pi * k / 0.8)  # jerk amplitude 0.3 (2 pi / 0.8)^3 ~ 145
    return {"colliding": (busy, line(0.0, 0.0, 10.0, T, start=1)),  # into the stopped car
            "off_centre": (free, off_centre), "off_road": (free, off_road),
            "slow": (free, line(0.0, 0.0, 2.0, T, start=1)), "jerky": (free, jerky),
            "fast": (free, line(0.0, 0.0, 18.0, T, start=1)),  # 1.2 x the 15 m/s limit
            "wrong_way": (free, wrong_way)}


# ----------------------------------------------------------------------------- helpers
def _single(name: str, weight: float = 1.0) -> ObjectiveSet:
    return ObjectiveSet.from_names([name]).with_weights(**{name: weight})


def cost(name: str, ctx, traj) -> float:
    """Unweighted cost of one trajectory ``[T, 4]`` (torch float32, as the stages see it)."""
    return breakdown(_single(name), ctx, np.asarray(traj)[None])[name][0]


def cost64(name: str, ctx, trajs):
    """Unweighted float64 torch cost ``[B]`` of trajectories ``[B, T, 4]`` (or one ``[T, 4]``)."""
    trajs = np.asarray(trajs, np.float64)
    one = trajs.ndim == 2
    x = torch.tensor(trajs[None] if one else trajs, dtype=torch.float64)
    out = guidance_loss(_single(name), ctx, dtype=torch.float64)(x).detach().numpy()
    return float(out[0]) if one else out


def violation(name: str, cases: dict | None = None):
    """``(context, trajectory)`` that violates ``name``: its built-in case, else the first case
    of ``cases`` (default :func:`violations`) on which it is > 0; AssertionError if none is."""
    cases = violations() if cases is None else cases
    if name in BUILTIN_VIOLATION and BUILTIN_VIOLATION[name] in cases:
        return cases[BUILTIN_VIOLATION[name]]
    for ctx, traj in cases.values():
        if cost(name, ctx, traj) > 0:
            return ctx, traj
    raise AssertionError(f"objective {name!r}: no trajectory of the catalogue "
                         f"{sorted(cases)} violates it (positive_on_violation)")


def _random_batch(seed: int = 0, n: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return IDEAL[None] + np.cumsum(rng.normal(0, 0.3, (n, T, 4)), axis=1) * [1, 1, 0.05, 0.5]


# ----------------------------------------------------------------------------- the checks
def _zero_on_ideal(name, cases):
    c = cost(name, contexts()[0], IDEAL)
    assert c == 0.0, f"cost {c} on the ideal lane-centred trajectory, expected exactly 0"


def _positive_on_violation(name, cases):
    ctx, bad = violation(name, cases)
    assert cost(name, ctx, bad) > 0.0, "cost 0 on its violating trajectory"


def _finite_nonnegative(name, cases):
    batch = _random_batch()
    for ctx in contexts():
        c = breakdown(_single(name), ctx, batch)[name]
        assert np.isfinite(c).all(), f"non-finite costs on random trajectories: {c}"
        assert (c >= 0).all(), f"negative costs on random trajectories: min {c.min()}"


def _batch_consistent(name, cases):
    ctx, bad = violation(name, cases)
    batch = np.concatenate([np.stack([IDEAL, bad]), _random_batch(1, 6)])
    together = cost64(name, ctx, batch)
    alone = np.array([cost64(name, ctx, b) for b in batch])
    assert np.allclose(together, alone, rtol=1e-9, atol=1e-12), (
        f"the cost of a trajectory depends on the rest of the batch: batched {together}, "
        f"one at a time {alone}")


def _guidance_matches_reward(name, cases):
    objs = _single(name, 2.5)
    ctx, bad = violation(name, cases)
    rng = np.random.default_rng(2)
    batch = np.stack([IDEAL, bad] + [bad + rng.normal(0, 0.05, bad.shape) for _ in range(6)])
    g = guidance_loss(objs, ctx)(torch.tensor(batch, dtype=torch.float64)).detach().numpy()
    r = mcts_reward(objs, ctx, compile=False)(batch)
    assert (r <= 0).all() and r[1] < 0, f"MCTS reward must be <= 0 and < 0 on the violation: {r}"
    assert np.allclose(-r, g, rtol=1e-6, atol=1e-9), f"guidance {g} != -reward {-r}"


def _gradient(name, cases):
    ctx, bad = violation(name, cases)
    loss = guidance_loss(_single(name), ctx, dtype=torch.float64)
    x = torch.tensor(bad[None], dtype=torch.float64, requires_grad=True)
    c0 = loss(x)
    (g,) = torch.autograd.grad(c0.sum(), x)
    assert torch.isfinite(g).all(), "non-finite torch gradient"
    assert g.abs().sum() > 0, "zero torch gradient on the violating trajectory"
    for step in (1e-1, 3e-2, 1e-2, 3e-3, 1e-3):  # a small enough step along -grad
        if loss(x.detach() - step * g / g.norm()).item() < c0.item():
            return
    raise AssertionError(f"no step along -grad lowered the cost {c0.item()}")


def _rejects_nonfinite(name, cases):
    objs = _single(name)
    ctx = contexts()[0]
    for bad in (np.nan, np.inf):
        traj = IDEAL.copy()
        traj[5, 1] = bad
        stages = (("guidance_loss", lambda x: guidance_loss(objs, ctx)(torch.tensor(x))),
                  ("mcts_reward", lambda x: mcts_reward(objs, ctx, compile=False)(x)),
                  ("breakdown", lambda x: breakdown(objs, ctx, x)))
        for stage, run in stages:
            try:
                run(traj[None])
            except ValueError as e:
                assert name in str(e), f"{stage}: the error on {bad} does not name it: {e}"
            else:
                raise AssertionError(f"{stage} accepted a trajectory containing {bad}")


def _casadi_parity(name, cases):
    spec = get(name)
    objs = ObjectiveSet.from_names([name])
    ctx, bad = violation(name, cases)
    ideal = casadi_breakdown(objs, contexts()[0], IDEAL)[name]
    assert abs(ideal) <= 1e-9, f"CasADi cost {ideal} on the ideal trajectory, expected 0"
    rng = np.random.default_rng(3)
    for traj in (bad, bad + rng.normal(0, 0.05, bad.shape) * [1, 1, 0, 0]):
        exact = cost64(name, ctx, traj)
        smooth = casadi_breakdown(objs, ctx, traj)[name]
        assert smooth > 0, f"CasADi cost {smooth} on the violating trajectory, expected > 0"
        assert abs(smooth - exact) <= spec.casadi_rtol * exact + 1e-6, (
            f"CasADi {smooth} vs torch {exact}: beyond casadi_rtol = {spec.casadi_rtol}")


_RUN = {"zero_on_ideal": _zero_on_ideal, "positive_on_violation": _positive_on_violation,
        "finite_nonnegative": _finite_nonnegative, "batch_consistent": _batch_consistent,
        "guidance_matches_reward": _guidance_matches_reward, "gradient": _gradient,
        "rejects_nonfinite": _rejects_nonfinite, "casadi_parity": _casadi_parity}


def check(name: str, *, checks=CHECKS, skip=(), cases: dict | None = None) -> tuple[str, ...]:
    """Run the contract checks on the registered objective ``name``.

    Args:
        checks: which of :data:`CHECKS` to run (default all); ``skip``: ones to leave out
            (e.g. ``"zero_on_ideal"`` for a term that is not 0 on a lane-centred 10 m/s drive).
        cases: ``{label: (PlanningContext, trajectory [80, 4])}`` to search for a violating
            trajectory (default :func:`violations`).
    Returns:
        The checks that ran (``casadi_parity`` only when the term has a CasADi form).
    Raises:
        AssertionError: ``"objective 'x' failed check 'y': ..."`` at the first failing check.
        KeyError: unknown objective or check name.
    """
    spec = get(name)
    unknown = sorted(set(checks) - set(CHECKS)) + sorted(set(skip) - set(CHECKS))
    if unknown:
        raise KeyError(f"unknown check(s) {unknown}; checks: {list(CHECKS)}")
    ran = []
    for c in CHECKS:
        if c not in checks or c in skip:
            continue
        if c == "casadi_parity" and Backend.CASADI not in spec.backends:
            continue
        try:
            _RUN[c](name, cases)
        except AssertionError as e:
            raise AssertionError(f"objective {name!r} failed check {c!r}: {e}") from e
        ran.append(c)
    return tuple(ran)
