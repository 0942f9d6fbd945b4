"""CommonRoad-native planning: a scenario file in, a checked CommonRoad solution out.

    reader.read_scenario   any 2020a / 2018b file: map, obstacles at 10 Hz, time base, checks
    problem.prepare        per planning problem: ego, goal, route to the goal, time limit
    loop.run               closed loop: planner + LQR tracker, KS plant, log replay, goal stop
    export                 solution states, repaired scenario copy, the drivability checker
    render                 GIF / PNG of the drive
    solver.solve           all of it, files written at once; ``diffusearch solve`` (CLI)

Entry points: :func:`diffusearch.solve` and ``diffusearch solve SCENARIO.xml[.gz]``.
"""
