"""Write small CommonRoad 2020a XML files for loader tests (no real data needed)."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np


def _state(tag: str, t: int, x: float, y: float, h: float, v: float) -> str:
    return (f"<{tag}><time><exact>{t}</exact></time><position><point><x>{float(x)!r}</x><y>{float(y)!r}</y>"
            f"</point></position><orientation><exact>{float(h)!r}</exact></orientation><velocity>"
            f"<exact>{float(v)!r}</exact></velocity><acceleration><exact>0.0</exact></acceleration>"
            f"</{tag}>")


def obstacle_xml(oid: int, x, y, h, v, first_step: int = 0, kind: str = "car",
                 length: float = 4.5, width: float = 1.8) -> str:
    """One dynamic obstacle with states at steps first_step, first_step + 1, ..."""
    shape = (f"<circle><radius>{length / 2}</radius></circle>" if kind == "pedestrian"
             else f"<rectangle><length>{length}</length><width>{width}</width></rectangle>")
    init = _state("initialState", first_step, x[0], y[0], h[0], v[0]).replace(
        "</initialState>", "<yawRate><exact>0.0</exact></yawRate><slipAngle><exact>0.0</exact>"
                           "</slipAngle></initialState>")
    traj = "".join(_state("state", first_step + k, x[k], y[k], h[k], v[k]) for k in range(1, len(x)))
    return (f'<dynamicObstacle id="{oid}"><type>{kind}</type><shape>{shape}</shape>{init}'
            f"<trajectory>{traj}</trajectory></dynamicObstacle>")


def scenario_xml(obstacles: list[str], dt: float = 0.1, version: str = "2020a",
                 bench_id: str = "DEU_Test-1_10_T-75", length_m: float = 2000.0) -> str:
    """A straight 2-lane road along +x (lanelets 1: y in [-2, 2], 2: y in [2, 6]) and obstacles."""
    def bound(y):
        xs = np.linspace(-100.0, length_m, 12)
        return "".join(f"<point><x>{float(x)!r}</x><y>{float(y)!r}</y></point>" for x in xs)

    lanes = (f'<lanelet id="1"><leftBound>{bound(2.0)}</leftBound><rightBound>{bound(-2.0)}'
             f'</rightBound><adjacentLeft ref="2" drivingDir="same"/><laneletType>interstate'
             f'</laneletType><trafficSignRef ref="9"/></lanelet>'
             f'<lanelet id="2"><leftBound>{bound(6.0)}</leftBound><rightBound>{bound(2.0)}'
             f'</rightBound><adjacentRight ref="1" drivingDir="same"/><laneletType>interstate'
             f"</laneletType></lanelet>"
             f'<trafficSign id="9"><trafficSignElement><trafficSignID>274</trafficSignID>'
             f"<additionalValue>27.78</additionalValue></trafficSignElement></trafficSign>")
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n<commonRoad timeStepSize="{dt}" '
            f'commonRoadVersion="{version}" author="test" affiliation="test" source="test" '
            f'benchmarkID="{bench_id}" date="2020-01-01"><location><geoNameId>-999</geoNameId>'
            f"<gpsLatitude>999.0</gpsLatitude><gpsLongitude>999.0</gpsLongitude></location>"
            f"<scenarioTags><interstate/></scenarioTags>{lanes}{''.join(obstacles)}</commonRoad>\n")


def straight_car(oid: int, x0: float, speed: float, steps: int, true_dt: float, y: float = 0.0,
                 accel: float = 0.0, first_step: int = 0, t0_s: float = 0.0) -> str:
    """A car along +x whose positions advance by the recorded speed over ``true_dt`` per step."""
    t = t0_s + np.arange(steps) * true_dt
    v = speed + accel * (t - t0_s)
    x = x0 + speed * (t - t0_s) + 0.5 * accel * (t - t0_s) ** 2
    return obstacle_xml(oid, x, np.full(steps, y), np.zeros(steps), v, first_step)


def write(path: Path, text: str, gz: bool = True) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = text.encode()
    path.write_bytes(gzip.compress(data) if gz else data)
    return path
