"""CommonRoad-native planning: a scenario file in, a checked CommonRoad solution out.

    reader.read_scenario -> loop.solve_problem (closed loop, log replay, stops at the goal)
    -> export.write_solution (+ a repaired scenario where the time step was wrong)
    -> export.check_solution (commonroad-drivability-checker) -> solver.SolveResult

Entry points: :func:`diffusearch.solve` and ``diffusearch solve SCENARIO.xml[.gz]``.
"""
