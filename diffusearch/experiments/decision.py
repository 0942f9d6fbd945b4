"""``diffusearch decide``: the closed-loop benchmark that decides whether a change helps.

One command runs the six rows that the method is judged by (``DECISION_ROWS``) with log-replay
and reactive agents on a fixed, seeded split (``decision_scenes``: ``per_dataset`` val scenes of
each dataset in seeded hash order, plus up to ``hard_per_dataset`` more from the hard split of
SinD and exiD), and writes beside the usual benchmark tables:

* ``decision.md``: CLS-NR / CLS-R per dataset, hard and all as mean [95 % bootstrap interval]
  over scenes; paired differences against ``pdm_closed`` and of ``diffusearch`` against
  ``diffusion_mcts`` (same scenes, paired bootstrap), so a reader sees whether a gap is real;
* the failure taxonomy: for every row and agent mode, how many scenes each multiplier zeroed or
  cut (at-fault collisions by type, drivable area, driving direction, no progress), and the CLS
  points lost to each metric (an exact additive split of ``100 - CLS``, see :func:`losses`);
* the planner time per step of every row (:func:`timing_table`), with the paired ratio of each
  variant row to its base and of the MCTS rows to ``pdm_closed``;
* ``worst/<row>/<k>_<scene>_<mode>.gif|png``: renders of the ``render_worst`` lowest-scoring
  simulations of every row (``diffusearch render`` on the saved rollouts).

    diffusearch decide --workers 2 --out out/decision      # ~60 + hard scenes, 6 rows, log + idm
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
from pathlib import Path

import numpy as np

from diffusearch.metrics.nuplan import MULTIPLIERS, WEIGHTS
from diffusearch.provenance import code_version, machine_line, write_section
from diffusearch.experiments import benchmark
from diffusearch.experiments.render import render
from diffusearch.sim.rollout_io import load_rollout
from diffusearch.experiments.scenes import DATASETS, benchmark_scenes
from diffusearch.experiments.store import rollout_path
from diffusearch.experiments.tables import MODE_LABEL, markdown

DECISION_ROWS = ("idm", "pdm_closed", "diffusion_only", "diffusion_guidance", "diffusion_mcts",
                 "diffusearch")
PER_DATASET = 20
HARD_PER_DATASET = 6
BOOTSTRAP = 2000
# compared beside every row vs pdm_closed (when both rows are in the run)
PAIRS = (("diffusearch", "diffusion_mcts"),)
_VARIANT_BASES = ("diffusearch", "diffusion_mcts")  # a row <base>_<variant> is paired with <base>


def variant_pairs(planners) -> list[tuple[str, str]]:
    """(a, b) paired rows: :data:`PAIRS`, then every ``<base>_<variant>`` row against its base."""
    present = set(planners)
    out = [pr for pr in PAIRS if pr[0] in present and pr[1] in present]
    out += [(p, base) for p in planners for base in _VARIANT_BASES
            if base in present and p.startswith(base + "_")]
    return out


_SHORT = {"no_ego_at_fault_collisions": "NC", "drivable_area_compliance": "DAC",
          "driving_direction_compliance": "DDC", "ego_is_making_progress": "MP",
          "ego_progress_along_expert_route": "EP", "time_to_collision_within_bound": "TTC",
          "speed_limit_compliance": "SL", "ego_is_comfortable": "C"}


def decision_scenes(data_dir=None, per_dataset: int = PER_DATASET,
                    hard_per_dataset: int = HARD_PER_DATASET, seed: int = 0,
                    duration_s: float = 15.0, split: str = "val"):
    """The decision split: ``per_dataset`` val scenes per dataset + extra hard val scenes.

    ``split="synthetic"`` takes ``per_dataset`` scenes of the synthetic suite instead (no data
    needed; for tests and a first look).

    Returns:
        (scenes, round-robin over the datasets (:func:`interleave`), number of candidates
        skipped as too short).
    """
    if split == "synthetic":
        return benchmark_scenes("synthetic", None, None, per_dataset, seed, duration_s,
                                min_duration_s=min(duration_s, 8.0))
    if split != "val":
        raise ValueError(f"decision split {split!r}: expected val or synthetic")
    val, short = benchmark_scenes("val", None, data_dir, per_dataset, seed, duration_s)
    names = {s.name for s in val}
    hard, short_h = ([], 0) if hard_per_dataset <= 0 else benchmark_scenes(
        "val-hard", None, data_dir, hard_per_dataset, seed, duration_s)
    extra = [s for s in hard if s.name not in names]
    return interleave(sorted(val + extra, key=lambda s: (s.dataset, s.name))), short + short_h


def interleave(scenes):
    """Round-robin over the datasets (each in its given order), so that every prefix of the
    job list (an interrupted run, the first rows of a resumed one) is a balanced sample."""
    groups: dict[str, list] = {}
    for s in scenes:
        groups.setdefault(s.dataset, []).append(s)
    out = []
    for i in range(max((len(g) for g in groups.values()), default=0)):
        out += [g[i] for g in groups.values() if i < len(g)]
    return out


# ----------------------------------------------------------------------------- statistics
def bootstrap_mean(values, n_boot: int = BOOTSTRAP, seed: int = 0,
                   alpha: float = 0.05) -> tuple[float, float, float]:
    """(mean, low, high): the mean and its percentile bootstrap interval (1 - alpha)."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, (n_boot, v.size))].mean(1)
    lo, hi = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    return float(v.mean()), float(lo), float(hi)


def _scores(rows, planner: str, mode: str, group: str) -> dict[str, float]:
    """{scenario: score} of one row, agent mode and group (dataset name, "hard" or "all")."""
    return {r["scenario"]: float(r["score"]) for r in rows
            if r["planner"] == planner and r["agents"] == mode and not r.get("error")
            and r.get("score") is not None
            and (group == "all" or (group == "hard" and r.get("hard")) or r.get("dataset") == group)}


def _fmt_ci(m, lo, hi) -> str:
    return "-" if not np.isfinite(m) else f"{100 * m:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def cls_ci_table(rows, groups, modes, planners):
    """CLS per row x (group, mode) as mean [95 % bootstrap interval] (n)."""
    header = ["planner"] + [f"{g} CLS-{MODE_LABEL.get(m, m)}" for g in groups for m in modes]
    out = []
    for p in planners:
        line = [p]
        for g in groups:
            for m in modes:
                s = _scores(rows, p, m, g)
                line.append(f"{_fmt_ci(*bootstrap_mean(list(s.values())))} ({len(s)})" if s else "-")
        out.append(line)
    return header, out


def paired_table(rows, groups, modes, pairs):
    """Mean paired difference a - b over the scenes both ran, with its bootstrap interval."""
    header = ["a - b"] + [f"{g} CLS-{MODE_LABEL.get(m, m)}" for g in groups for m in modes]
    out = []
    for a, b in pairs:
        line = [f"{a} - {b}"]
        for g in groups:
            for m in modes:
                sa, sb = _scores(rows, a, m, g), _scores(rows, b, m, g)
                common = sorted(set(sa) & set(sb))
                d = [sa[k] - sb[k] for k in common]
                line.append(f"{_fmt_ci(*bootstrap_mean(d))} ({len(d)})" if d else "-")
        out.append(line)
    return header, out


def step_ms(row, rollout_dir: Path | None = None) -> float | None:
    """A simulation's median planner time per step after the first [ms]: the row's
    ``planner_ms_median``, else from its saved rollout's step times, else None."""
    if row.get("planner_ms_median") is not None:
        return float(row["planner_ms_median"])
    if rollout_dir is None:
        return None
    src = Path(f"{rollout_path(rollout_dir, row['key'])}.json")
    try:
        rt = json.loads(src.read_text())["info"]["planner_runtime_s"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return benchmark.steady_median_ms(rt) if rt else None


def _step_ms(rows, planner: str, rollout_dir: Path | None) -> dict[tuple[str, str], float]:
    """{(agents, scenario): median step time [ms]} of one row's finished simulations."""
    out = {}
    for r in rows:
        if r["planner"] == planner and not r.get("error"):
            t = step_ms(r, rollout_dir)
            if t is not None:
                out[(r["agents"], r["scenario"])] = t
    return out


def timing_table(rows, planners, pairs, rollout_dir: Path | None = None):
    """Planner time per closed-loop step: per row the median and p90 over its simulations of
    each one's median step time after the first step (:func:`step_ms`); per pair a / b the
    median [p10, p90] of their ratio over the simulations both ran (same scene and agents;
    the rows ran at different times of the run, so the machine is shared only roughly)."""
    header = ["row", "simulations", "median ms per step", "p90 ms per step", "paired ratio"]
    times = {p: _step_ms(rows, p, rollout_dir)
             for p in dict.fromkeys([*planners, *(p for pair in pairs for p in pair)])}
    ratio: dict[str, list[str]] = {}
    for a, b in pairs:
        ta, tb = times[a], times[b]
        q = [ta[k] / tb[k] for k in sorted(set(ta) & set(tb)) if tb[k] > 0]
        if q:
            lo, med, hi = np.quantile(q, [0.1, 0.5, 0.9])
            ratio.setdefault(a, []).append(f"/ {b}: {med:.2f} [{lo:.2f}, {hi:.2f}] ({len(q)})")
    out = []
    for p in planners:
        t = list(times[p].values())
        if not t:
            continue
        out.append([p, str(len(t)), f"{np.median(t):.1f}", f"{np.quantile(t, 0.9):.1f}",
                    "; ".join(ratio.get(p, [])) or "-"])
    return header, out


def losses(metrics: dict[str, float]) -> dict[str, float]:
    """Exact split of ``1 - score`` into the share lost to each metric.

    score = M x W with M the product of the multipliers and W the weighted mean. The multipliers
    are taken in order (NC, DAC, MP, DDC): with p the product of those before, multiplier m costs
    p (1 - m); the weighted part costs M (1 - W), split as M w_k (1 - m_k) / sum(w). The values sum
    to ``1 - score``.
    """
    out, p = {}, 1.0
    for k in MULTIPLIERS:
        m = float(metrics[k])
        out[k], p = p * (1.0 - m), p * m
    wsum = sum(WEIGHTS.values())
    for k, w in WEIGHTS.items():
        out[k] = p * w * (1.0 - float(metrics[k])) / wsum
    return out


def _collision_types(row) -> list[str]:
    return [c["type"] for c in (row.get("ours") or {}).get("collisions", []) if c.get("at_fault")]


def taxonomy_table(rows, planners, modes):
    """Per row x mode: scenes cut by each multiplier, at-fault collision types, points lost."""
    lost_keys = list(MULTIPLIERS) + list(WEIGHTS)
    header = (["planner", "agents", "n", "CLS", "NC<1 (types)", "DAC=0", "DDC<1", "MP=0"]
              + [f"lost {_SHORT[k]}" for k in lost_keys])
    out = []
    for p in planners:
        for m in modes:
            sel = [r for r in rows if r["planner"] == p and r["agents"] == m
                   and not r.get("error") and r.get("score") is not None]
            if not sel:
                continue
            met = [r["metrics"] for r in sel]
            types: dict[str, int] = {}
            for r in sel:
                for t in _collision_types(r):
                    types[t] = types.get(t, 0) + 1
            nc = sum(x["no_ego_at_fault_collisions"] < 1 for x in met)
            tstr = ", ".join(f"{k} {v}" for k, v in sorted(types.items(), key=lambda kv: -kv[1]))
            lost = [losses(x) for x in met]
            line = [p, MODE_LABEL.get(m, m), str(len(sel)),
                    f"{100 * np.mean([r['score'] for r in sel]):.1f}",
                    f"{nc}" + (f" ({tstr})" if tstr else ""),
                    str(sum(x["drivable_area_compliance"] == 0 for x in met)),
                    str(sum(x["driving_direction_compliance"] < 1 for x in met)),
                    str(sum(x["ego_is_making_progress"] == 0 for x in met))]
            line += [f"{100 * np.mean([lo[k] for lo in lost]):.1f}" for k in lost_keys]
            out.append(line)
    return header, out


def cause(row) -> str:
    """The first multiplier that cut a simulation's score, else its largest weighted loss."""
    m = row["metrics"]
    if m["no_ego_at_fault_collisions"] < 1:
        return "at-fault collision (" + ", ".join(_collision_types(row) or ["?"]) + ")"
    for k, text in (("drivable_area_compliance", "off the drivable area"),
                    ("driving_direction_compliance", "against the driving direction"),
                    ("ego_is_making_progress", "no progress")):
        if m[k] < 1:
            return text
    lo = losses(m)
    k = max(WEIGHTS, key=lambda k: lo[k])
    return f"weighted: {_SHORT[k]} ({100 * lo[k]:.0f} points)" if lo[k] > 0 else "none"


def worst(rows, planner: str, k: int) -> list[dict]:
    """The ``k`` lowest-scoring simulations of ``planner`` (ties by scenario and mode)."""
    sel = [r for r in rows if r["planner"] == planner and not r.get("error")
           and r.get("score") is not None]
    return sorted(sel, key=lambda r: (r["score"], r["scenario"], r["agents"]))[:k]


def report(rows, datasets, planners, modes, render_paths: dict | None = None,
           rollout_dir: Path | None = None) -> str:
    """The decision tables as markdown (see the module docstring); ``rollout_dir``: where the
    step times of rows stored without ``planner_ms_median`` are read."""
    groups = list(datasets) + ["hard", "all"]
    h1, r1 = cls_ci_table(rows, groups, modes, planners)
    pairs = [(p, "pdm_closed") for p in planners if p != "pdm_closed" and "pdm_closed" in planners]
    pairs += variant_pairs(planners)
    h2, r2 = paired_table(rows, groups, modes, pairs)
    h3, r3 = taxonomy_table(rows, planners, modes)
    h4, r4 = timing_table(rows, planners, [pr for pr in pairs if pr[1] != "pdm_closed"]
                          + [(p, "pdm_closed") for p in planners
                             if p in ("diffusearch", "diffusion_mcts") and "pdm_closed" in planners],
                          rollout_dir)
    md = ("#### Closed-loop score: 100 x mean CLS [95 % bootstrap interval over scenes] "
          "(scenes)\n\n" + markdown(h1, r1))
    if r2:
        md += ("\n#### Paired differences (same scenes; 100 x mean of a - b [95 % bootstrap "
               "interval]; an interval that excludes 0 is a real difference)\n\n"
               + markdown(h2, r2))
    md += ("\n#### Failure taxonomy (scenes cut by each multiplier; CLS points lost to each "
           "metric, summing to 100 - CLS)\n\n" + markdown(h3, r3))
    if r4:
        md += ("\n#### Planner time per step (median and p90 over simulations of each one's "
               "median step time after the first step; the workers share the machine)\n\n"
               + markdown(h4, r4))
    lines = []
    for p in planners:
        for r in worst(rows, p, 5):
            path = (render_paths or {}).get(r["key"])
            where = f" -> `{path}`" if path else ""
            lines.append(f"| {p} | {r['scenario']} | {MODE_LABEL.get(r['agents'], r['agents'])} "
                         f"| {100 * r['score']:.1f} | {cause(r)}{where} |")
    if lines:
        md += ("\n#### Five worst simulations per row\n\n| planner | scene | agents | CLS | "
               "first cause |\n|---|---|---|---|---|\n" + "\n".join(lines) + "\n")
    return md


def render_worst(rows, planners, rollout_dir: Path, out_dir: Path, k: int) -> dict[str, str]:
    """GIF + PNG of the ``k`` worst simulations per row from the saved rollouts -> {key: path}
    (a render newer than its rollout is kept, not drawn again)."""
    paths = {}
    for p in planners:
        for i, r in enumerate(worst(rows, p, k)):
            src = Path(f"{rollout_path(rollout_dir, r['key'])}.npz")
            if not src.is_file():
                continue
            scene = r["scenario"].replace("/", "_")
            dst = out_dir / p / f"{i + 1}_{scene}_{r['agents']}.gif"
            png = dst.with_suffix(".png")
            if dst.is_file() and png.is_file() and \
                    min(dst.stat().st_mtime, png.stat().st_mtime) >= src.stat().st_mtime:
                paths[r["key"]] = str(png)
                continue
            try:
                render(load_rollout(src), dst, every=3)
                paths[r["key"]] = str(png)
            except Exception as e:  # noqa: BLE001 - a failed render must not lose the tables
                print(f"render of {r['key']} failed: {type(e).__name__}: {e}")
    return paths


# ----------------------------------------------------------------------------- CLI
# options that select the scenes, the rows or the simulations: named when not at their default
_RUN_OPTIONS = ("planners", "agents", "data", "split", "per_dataset", "hard", "max_scenes",
                "datasets", "duration", "seed", "workers", "out")
_ALWAYS_NAMED = frozenset({"split", "per_dataset", "hard", "workers", "out"})


def command_line(args: argparse.Namespace) -> str:
    """The ``diffusearch decide`` command that reproduces the run (:data:`_RUN_OPTIONS`; those
    left at their parser defaults omitted, except the split's size, the workers and ``--out``)."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    defaults = vars(parser.parse_args([]))
    parts = ["diffusearch decide"]
    for name in _RUN_OPTIONS:
        value = getattr(args, name)
        if name in _ALWAYS_NAMED or value != defaults[name]:
            text = f"{value:g}" if isinstance(value, float) else value
            parts.append(f"--{name.replace('_', '-')} {text}")
    return " ".join(parts)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--planners", type=benchmark._planner_list, default=",".join(DECISION_ROWS))
    p.add_argument("--agents", type=benchmark._agent_list, default="log,idm")
    p.add_argument("--data", default=None, help="CommonRoad data folder (default: shared data)")
    p.add_argument("--split", default="val", help="val (the decision split) | synthetic")
    p.add_argument("--per-dataset", type=benchmark._int_at_least(1), default=PER_DATASET,
                   help="val scenes per dataset (seeded hash order)")
    p.add_argument("--max-scenes", type=benchmark._int_at_least(1), default=None,
                   help="only the first N scenes of the split (datasets interleaved)")
    p.add_argument("--datasets", default=None,
                   help="only these datasets' scenes (comma list, e.g. SinD; default all)")
    p.add_argument("--hard", type=benchmark._int_at_least(0), default=HARD_PER_DATASET,
                   help="extra hard val scenes per dataset (SinD, exiD)")
    p.add_argument("--workers", type=benchmark._workers, default="2",
                   help="N local processes (0: in-process) or 'ray'")
    p.add_argument("--ray-address", default=None)
    p.add_argument("--out", default="out/decision", help="one run at a time: <out>/.lock")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--duration", type=benchmark._seconds, default=15.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--render-worst", type=int, default=5, help="renders per row (0: none)")
    p.add_argument("--referee", action=argparse.BooleanOptionalAction, default=False)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--report-only", action="store_true",
                   help="tabulate the store in --out without simulating what is missing")
    p.add_argument("--rescore", action="store_true",
                   help="score the stored simulations again from their rollouts with the current "
                        "metrics, then tabulate (implies --report-only)")
    p.add_argument("--section", default=None,
                   help="also write the tables into this doc (e.g. docs/CLOSED_LOOP.md)")
    p.add_argument("--section-name", default="decision",
                   help="the doc's block to write: <!-- NAME:begin --> ... <!-- NAME:end -->")


def run(args: argparse.Namespace) -> int:
    if args.per_dataset < 1 or args.hard < 0:
        raise SystemExit("--per-dataset must be >= 1 and --hard >= 0")
    benchmark._check(args.workers, benchmark._workers, "--workers")
    with benchmark.out_lock(args.out):  # the whole run: simulations, renders, decision.md
        return _run(args, benchmark)


def _code_version(out: Path, fresh: bool, code_version) -> str:
    """The commit the run's simulations started from: written to ``<out>/code_version`` by a
    fresh run, read back by a resumed or report-only one (later resumes may run newer code)."""
    path = out / "code_version"
    if (fresh and not (out / "results.jsonl").exists()) or not path.exists():
        out.mkdir(parents=True, exist_ok=True)
        now = _dt.datetime.now(_dt.timezone.utc)
        path.write_text(f"{code_version()}, simulations started {now:%Y-%m-%d %H:%M} UTC\n")
    return path.read_text().strip()


def _row_commits(rows: list[dict], planners, version: str) -> str:
    """A header line naming the commit each row's simulations ran, if they are not all the
    run's first commit (rows resumed with newer code; rows without a record ran the first)."""
    first = version.split(",")[0].strip()
    commits = {p: sorted({r.get("code") or first for r in rows if r["planner"] == p})
               for p in planners}
    if all(c in ([], [first]) for c in commits.values()):
        return ""
    return "  \nCommits per row: " + ", ".join(f"{p} {' + '.join(c)}" for p, c in commits.items()
                                               if c) + "."


def _scored_line(rows: list[dict]) -> str:
    """A header line naming the commit(s) whose metrics scored the stored rollouts again
    (``decide --rescore``); empty when every row was scored by its own simulation."""
    scored = sorted({r["scored"] for r in rows if r.get("scored")})
    if not scored:
        return ""
    failed = sum(bool(r.get("rescore_error")) for r in rows)
    return (f"  \nScored again from the stored rollouts with the metrics of commit "
            f"{' + '.join(scored)} (`--rescore`; the simulations are those above"
            + (f"; {failed} rollouts unreadable, scored as simulated" if failed else "") + ").")


def _run(args: argparse.Namespace, benchmark) -> int:
    started = _dt.datetime.now(_dt.timezone.utc)
    load = os.getloadavg()[0]
    scenes, short = decision_scenes(args.data, args.per_dataset, args.hard, args.seed,
                                    args.duration, args.split)
    if not scenes:
        raise SystemExit("decide: no scenes (is the data folder there? see --data)")
    if args.datasets:
        keep = {d.strip() for d in args.datasets.split(",") if d.strip()}
        unknown = keep - {s.dataset for s in scenes}
        if unknown:
            raise SystemExit(f"decide --datasets: no scenes of {sorted(unknown)} in the split")
        scenes = [s for s in scenes if s.dataset in keep]
    total = len(scenes)
    scenes = scenes[:args.max_scenes] if args.max_scenes else scenes
    out = Path(args.out)
    report_only = args.report_only or args.rescore
    if args.rescore:
        if not (out / "results.jsonl").exists():
            raise SystemExit(f"decide --rescore: no store {out / 'results.jsonl'}")
        counts = benchmark.rescore_store(out, progress=not args.no_progress)
        print(f"rescored {counts['rescored']} simulations ({counts['changed']} changed, "
              f"{counts['failed']} unreadable rollouts)")
    version = _code_version(out, not (args.resume or report_only), code_version)
    planners, modes, rows, stats = benchmark.run_on_scenes(
        scenes, args.planners, args.agents, out, workers=args.workers,
        ray_address=args.ray_address, resume=args.resume or report_only,
        duration_s=args.duration,
        seed=args.seed, referee=args.referee, save_rollouts=True,
        progress=not args.no_progress, simulate_missing=not report_only)
    renders = (render_worst(rows, planners, out / "rollouts", out / "worst", args.render_worst)
               if args.render_worst > 0 else {})
    datasets = (["synthetic"] if args.split == "synthetic"
                else [d for d in DATASETS if any(s.dataset == d for s in scenes)])
    md = report(rows, datasets, planners, modes, renders, out / "rollouts")
    n_hard = sum(1 for s in {r["scenario"]: r.get("hard") for r in rows}.values() if s)
    head = (f"Command: `{command_line(args)}`  \n"
            f"Tabulated: {started:%Y-%m-%d %H:%M} UTC  \n"
            f"Machine: {machine_line()}; load average {load:.1f} at the start; "
            f"commit {version}  \n"
            f"{len(scenes)} scenes (" + (f"the first {len(scenes)} of {total}: " if len(scenes) < total
                                        else "") +
            f"{args.per_dataset} val per dataset, seeded hash order, + "
            f"hard val scenes, interleaved by dataset; {n_hard} hard in all; {short} candidates "
            f"too short), "
            f"{len(rows)} simulations, {sum(bool(r.get('error')) for r in rows)} errors, "
            f"{stats['wall_s']:.0f} s wall for the {stats['done']} run now.  \n"
            "Simulations per row: " + ", ".join(
                f"{p} {sum(r['planner'] == p and not r.get('error') for r in rows)}"
                for p in planners) + "." + _row_commits(rows, planners, version)
            + _scored_line(rows) + "\n\n")
    (out / "decision.md").write_text(head + md)
    (out / "decision_scenes.json").write_text(json.dumps([s.name for s in scenes], indent=1))
    print(head + md)
    if args.section:
        write_section(Path(args.section), args.section_name, head + md)
    return 0
