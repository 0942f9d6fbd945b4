"""``diffusearch solve``: CommonRoad scenario in, checked CommonRoad solution out.

Scenarios built here with commonroad-io (a straight two-lanelet road, one car ahead, a planning
problem), the same file as 2018b, bad inputs, and shared recordings (skipped without
``../shared/data``). Every written solution is re-checked here with
commonroad-drivability-checker's ``valid_solution`` on the files as written.
"""

from __future__ import annotations

import dataclasses
import gzip
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

import diffusearch
from diffusearch.cli import main
from diffusearch.commonroad_io.reader import SolveInputError
from diffusearch.commonroad_io.solver import SolveResult, solve
from diffusearch.data.commonroad import read_bytes

BENCHMARK_ID = "ZAM_Test-1_1_T-1"


def _lanelet(lid: int, x0: float, x1: float, y: float = 0.0, succ=(), pred=(),
             reverse: bool = False):
    from commonroad.scenario.lanelet import Lanelet, LaneletType

    x = np.linspace(x0, x1, 11)[::-1 if reverse else 1]
    side = -1.0 if reverse else 1.0
    return Lanelet(left_vertices=np.c_[x, np.full(11, y + side * 1.75)],
                   center_vertices=np.c_[x, np.full(11, y)],
                   right_vertices=np.c_[x, np.full(11, y - side * 1.75)], lanelet_id=lid,
                   successor=list(succ), predecessor=list(pred),
                   lanelet_type={LaneletType.UNKNOWN})


def write_scenario(path: Path, goal_center=(90.0, 0.0), goal_length: float = 12.0,
                   goal_time=(0, 200), goal_velocity=None, initial_xy=(5.0, 0.0),
                   with_problem: bool = True, island: bool = False) -> Path:
    """A 220 m straight road (lanelets 1 -> 2), a car ahead at 12 m/s for 20 s, the ego at 10
    m/s; the goal a rectangle on the road. ``island``: an unconnected opposite lanelet 3."""
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.common.util import Interval
    from commonroad.geometry.shape import Rectangle
    from commonroad.planning.goal import GoalRegion
    from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Location, Scenario, ScenarioID
    from commonroad.scenario.state import CustomState, InitialState, KSState
    from commonroad.scenario.trajectory import Trajectory

    sc = Scenario(dt=0.1, scenario_id=ScenarioID.from_benchmark_id(BENCHMARK_ID, "2020a"),
                  location=Location())
    sc.add_objects(_lanelet(1, 0, 100, succ=[2]))
    sc.add_objects(_lanelet(2, 100, 220, pred=[1]))
    if island:
        sc.add_objects(_lanelet(3, 0, 220, y=30.0, reverse=True))
    shape = Rectangle(4.5, 1.8)
    init = InitialState(time_step=0, position=np.array([40.0, 0.0]), orientation=0.0,
                        velocity=12.0, acceleration=0.0, yaw_rate=0.0, slip_angle=0.0)
    traj = [KSState(time_step=k, position=np.array([40.0 + 1.2 * k, 0.0]), orientation=0.0,
                    velocity=12.0, steering_angle=0.0) for k in range(1, 200)]
    sc.add_objects(DynamicObstacle(sc.generate_object_id(), ObstacleType.CAR, shape, init,
                                   TrajectoryPrediction(Trajectory(1, traj), shape)))
    problems = PlanningProblemSet()
    if with_problem:
        ego = InitialState(time_step=0, position=np.array(initial_xy, float), orientation=0.0,
                           velocity=10.0, acceleration=0.0, yaw_rate=0.0, slip_angle=0.0)
        kw = dict(time_step=Interval(*goal_time),
                  position=Rectangle(goal_length, 3.5, center=np.array(goal_center, float)))
        if goal_velocity is not None:
            kw["velocity"] = Interval(*goal_velocity)
        problems.add_planning_problem(PlanningProblem(sc.generate_object_id(), ego,
                                                      GoalRegion([CustomState(**kw)])))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        CommonRoadFileWriter(sc, problems, author="test", affiliation="test",
                             source="hand-made", tags=set()).write_to_file(
            str(path), OverwriteExistingFile.ALWAYS)
    return path


def to_2018b(src: Path, dst: Path) -> Path:
    """The same scenario in the CommonRoad 2018b format (obstacle/role, no location/tags)."""
    s = src.read_text()
    s = s.replace('commonRoadVersion="2020a"', 'commonRoadVersion="2018b" tags="highway"')
    s = re.sub(r"\s*<location>.*?</location>", "", s, flags=re.DOTALL)
    s = re.sub(r"\s*<scenarioTags\s*/>", "", s)
    s = re.sub(r"\s*<laneletType>[^<]*</laneletType>", "", s)
    s = re.sub(r'<dynamicObstacle id="(\d+)">', r'<obstacle id="\1">\n    <role>dynamic</role>', s)
    dst.write_text(s.replace("</dynamicObstacle>", "</obstacle>"))
    return dst


def recheck(scenario_file: str | Path, solution_file: str | Path) -> bool:
    """commonroad-drivability-checker's own verdict (``valid_solution``) on the written files."""
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.solution import CommonRoadSolutionReader
    from commonroad.common.util import FileFormat
    from commonroad_dc.feasibility.solution_checker import valid_solution

    xml = read_bytes(Path(scenario_file))  # plain or gzip
    scenario, problems = CommonRoadFileReader(xml, file_format=FileFormat.XML).open()
    solution = CommonRoadSolutionReader.open(str(solution_file))
    return bool(valid_solution(scenario, problems, solution)[0])


# ----------------------------------------------------------------------------- built scenarios
def test_built_scenario_solved_and_checked(tmp_path, capsys):
    src = write_scenario(tmp_path / f"{BENCHMARK_ID}.xml")
    out = tmp_path / "out"
    assert main(["solve", str(src), "--planner", "idm", "--out", str(out), "--every", "20"]) == 0
    text = capsys.readouterr().out
    assert "verdict (commonroad-drivability-checker solution checker): VALID" in text
    assert "dataset ZAM_Test from the benchmark id" in text
    assert "declared timeStepSize 0.1 s confirmed" in text
    names = {p.name for p in out.iterdir()}
    solution = f"solution_KS2:JB1:{BENCHMARK_ID}:2020a.xml"
    assert solution in names and recheck(src, out / solution)
    assert {"summary.txt", "summary.json"} <= names
    assert any(n.endswith(".gif") for n in names) and any(n.endswith(".png") for n in names)
    assert not any(n.endswith(".repaired.xml") for n in names)  # the declared step is right
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]  # no temp left


def test_python_api_2018b_and_pm(tmp_path):
    src = to_2018b(write_scenario(tmp_path / "a.xml", goal_center=(50.0, 0.0)),
                   tmp_path / f"{BENCHMARK_ID}.xml")
    res = diffusearch.solve(src, planner="idm", out=tmp_path / "o", render=False)
    assert isinstance(res, SolveResult) and res.version == "2018b"
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.valid = False  # type: ignore[misc]
    (p,) = res.problems
    assert res.valid and p.goal_reached and not p.collided and not p.offroad
    assert p.verdict.feasible and p.metrics["score"] > 0.9
    pm = solve(src, planner="idm", out=tmp_path / "pm", render=False, vehicle_model="PM")
    assert pm.valid
    assert Path(pm.solution_file).name == f"solution_PM2:JB1:{BENCHMARK_ID}:2018b.xml"


def test_goal_time_interval_waits_inside_goal(tmp_path):
    """Arriving before the goal's time interval opens: the ego stops in the goal and waits."""
    src = write_scenario(tmp_path / f"{BENCHMARK_ID}.xml", goal_center=(60.0, 0.0),
                         goal_length=16.0, goal_time=(80, 150), goal_velocity=(0.0, 15.0))
    res = solve(src, planner="idm", out=tmp_path / "o", render=False)
    (p,) = res.problems
    assert p.early_stop and p.goal_reached and p.goal_time_step >= 80
    assert res.valid


def _bad(tmp_path, kind: str) -> Path:
    p = tmp_path / f"{BENCHMARK_ID}.xml"
    if kind == "not xml":
        p.write_text("just some text\n")
    elif kind == "other xml":
        p.write_text('<?xml version="1.0"?>\n<osm version="0.6"><node id="1"/></osm>\n')
    elif kind == "truncated gzip":
        write_scenario(p)
        gz = tmp_path / f"{BENCHMARK_ID}.xml.gz"
        gz.write_bytes(gzip.compress(p.read_bytes())[:400])
        return gz
    elif kind == "no planning problem":
        write_scenario(p, with_problem=False)
    elif kind == "goal off the map":
        write_scenario(p, goal_center=(90.0, 60.0))
    elif kind == "initial state off the map":
        write_scenario(p, initial_xy=(5.0, -40.0))
    elif kind == "no route":
        write_scenario(p, goal_center=(90.0, 30.0), island=True)
    return p


@pytest.mark.parametrize("kind,message", [
    ("not xml", "not a CommonRoad XML file"),
    ("other xml", "not a CommonRoad XML file"),
    ("truncated gzip", "gzip"),
    ("no planning problem", "no planning problem"),
    ("goal off the map", "goal region 0 around (90.0, 60.0) is off the map"),
    ("initial state off the map", "initial state at (5.0, -40.0) is off the map"),
    ("no route", "no route along the lanelet graph"),
])
def test_bad_input_one_line_nonzero_nothing_written(tmp_path, capsys, kind, message):
    src = _bad(tmp_path, kind)
    out = tmp_path / "out"
    assert main(["solve", str(src), "--planner", "idm", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {src}: ") and message in err[0], err
    assert not out.exists()
    assert {p.name for p in tmp_path.iterdir()} == {src.name, f"{BENCHMARK_ID}.xml"}
    with pytest.raises(SolveInputError):
        solve(src, planner="idm", out=out)
    assert not out.exists()


def test_unknown_planner_is_one_line(tmp_path, capsys):
    src = write_scenario(tmp_path / f"{BENCHMARK_ID}.xml")
    assert main(["solve", str(src), "--planner", "nope", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown planner row 'nope'" in err[0]
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- shared recordings
@pytest.mark.parametrize("name,planner,dt", [
    ("highD/DEU_LocationAUpper43-1_4375_T-150", "pdm_closed", 0.2),
    ("SinD/CHN_SIND-834_75_T-150", "idm", 0.5),
    ("exiD/DEU_AachenBrand-1_431654_T-1729", "pdm_closed", 0.2),
])
def test_shared_recording_solved_and_checked(data_dir, tmp_path, name, planner, dt):
    src = Path(data_dir) / f"{name}.cr.xml.gz"
    res = solve(src, planner=planner, out=tmp_path / "o", render=False)
    assert res.dt_s == dt and res.dataset == name.split("/")[0]
    (p,) = res.problems
    assert p.goal_reached and res.valid, res.summary
    assert recheck(res.checked_against, res.solution_file)
    steps = [s.time_step for s in _solution_states(res)]
    assert steps == list(range(steps[0], steps[0] + len(steps)))
    if res.dt_declared_s != dt:  # highD, SinD: checked against the corrected copy
        repaired = Path(res.repaired_scenario)
        assert res.checked_against == str(repaired) and repaired.exists()
        assert f'timeStepSize="{dt:g}"' in repaired.read_text()[:2000]
        assert f"checked against {repaired.name}" in res.summary
    else:  # exiD: the declared step is right, checked against the input itself
        assert res.repaired_scenario is None and res.checked_against == str(src)


def _solution_states(res: SolveResult):
    from commonroad.common.solution import CommonRoadSolutionReader

    sol = CommonRoadSolutionReader.open(res.solution_file)
    return sol.planning_problem_solutions[0].trajectory.state_list


def test_shared_recording_diffusion_mcts(data_dir, tmp_path):
    """The hybrid planner (diffusion proposal + MCTS) for 1.6 s of a highD window."""
    src = Path(data_dir) / "highD" / "DEU_LocationALower30-1_300_T-75.cr.xml.gz"
    res = solve(src, planner="diffusion_mcts", out=tmp_path / "o", render=False)
    assert res.problems[0].goal_reached and res.valid, res.summary
    assert recheck(res.checked_against, res.solution_file)


def test_loop_global_rng_reseeding_is_an_explicit_option(tmp_path, monkeypatch):
    """The CommonRoad loop re-seeds the global RNGs before each planning call by default (as
    ``simulate`` does) and leaves them alone with ``reseed_global_rngs=False``."""
    from diffusearch.commonroad_io import loop

    calls = []
    monkeypatch.setattr(loop, "seed_global_rngs", calls.append)
    src = write_scenario(tmp_path / "a.xml", goal_center=(50.0, 0.0))
    on = solve(src, planner="idm", out=tmp_path / "on", render=False, check=False)
    assert calls and on.problems[0].goal_reached
    calls.clear()
    real_run = loop.run
    monkeypatch.setattr(loop, "run", lambda *a, **k: real_run(*a, **k, reseed_global_rngs=False))
    off = solve(src, planner="idm", out=tmp_path / "off", render=False, check=False)
    assert not calls and off.problems[0].goal_reached
