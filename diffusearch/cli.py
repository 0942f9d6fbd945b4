"""Command-line entry point ``diffusearch <command> ...``.

Each command lives in the module that owns its step of the data flow; the module defines
``add_arguments(parser)`` and ``run(args) -> int``. This file only dispatches.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    # name: (module, one-line help)
    "render-synthetic": ("diffusearch.synthetic.render", "render synthetic scenarios to PNG"),
    "data-stats": ("diffusearch.experiments.data_stats",
                   "summarise the CommonRoad recordings (docs/DATA.md)"),
    "train": ("diffusearch.experiments.train", "train the joint diffusion model on the CPU"),
    "eval-openloop": ("diffusearch.experiments.openloop",
                      "open-loop ADE/FDE and safety of the model"),
    "benchmark": ("diffusearch.experiments.benchmark", "closed-loop nuPlan-style benchmark"),
    "decide": ("diffusearch.experiments.decision",
               "the decision benchmark: 6 rows, CIs, failure taxonomy"),
    "render": ("diffusearch.experiments.render", "PNG and animation of a closed-loop run"),
    "solve": ("diffusearch.commonroad_io.solver", "plan a CommonRoad file, write + check solution"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="diffusearch", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    argv = sys.argv[1:] if argv is None else argv
    wanted = argv[0] if argv and argv[0] in COMMANDS else None
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        if name == wanted:  # import only the module of the command being run
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    args = parser.parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
