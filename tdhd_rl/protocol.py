"""A sweep's cells: which have finished, which were started and not finished, which are still to
run, and what the rest costs on this machine.

    python -m tdhd_rl.protocol +experiment=study_tissue_image
    python -m tdhd_rl.protocol +experiment=study_needle +delay=hold_d3 strategy=fixed_s5,tdhd_needle_state
    python -m tdhd_rl.protocol --experiments study_needle,study_needle_calibration   # a row each
    python -m tdhd_rl.protocol +experiment=study_tissue_rdt --calibration +experiment=study_tissue_rdt_calibration

The overrides are ``tdhd_rl.evaluate``'s: the sweep is expanded as Hydra's basic sweeper expands
it (the experiment's ``hydra.sweeper.params``, then the command line's), each job's folder is
``hydra.sweep.dir`` / ``hydra.sweep.subdir`` as Hydra names it, and a folder counts as finished
only where its metrics.json is a finished run of the job's cell (:func:`tdhd_rl.evaluate.finished`:
the checkpoint's content, the env, the strategy, the seeds...). A finished cell's wall time is its
metrics' ``wall_s``; cells run before that was recorded give the time from their ``.hydra`` folder
to their metrics.json, and say so. The time left is each missing cell's strategy's median wall
time here (the median of every finished cell where that strategy has none), as one job.

With ``--calibration <overrides>`` (the calibration sweep: the sweep's overrides without its
``strategy``, with these in place of those of the same key) the fixed horizons the calibration
sweeps are narrowed to each condition's s_best, chosen on that condition's finished calibration
cells by the tables' rule (:func:`tdhd_rl.summarize._best_fixed`), and the report ends with the
``tdhd_rl.evaluate`` command of each condition's cells still to run: the protocol's cheapest
path (calibrate, then only s_best and the adaptive strategies on the evaluation seeds).
"""
from __future__ import annotations

import argparse
import json
import statistics
from dataclasses import dataclass
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf, open_dict

from tdhd_rl.evaluate import finished, run_cell, validate
from tdhd_rl.summarize import _best_fixed, _stage_names, load_runs, markdown_table

CONF = Path(__file__).resolve().parents[1] / "conf"
COLUMN = "strategy"  # the tables' columns: one per strategy swept; the other swept keys are the rows
STATES = ("finished", "started", "missing", "another cell")


@dataclass
class Cell:
    """One job of the sweep."""
    overrides: list[str]  # the job's overrides as the sweeper hands them to the launcher
    out_dir: Path  # sweep_dir / the job's subdir
    sweep_dir: Path
    state: str  # one of STATES
    metrics: dict | None = None  # a finished cell's metrics.json
    wall_s: float | None = None
    wall_from_files: bool = False  # wall_s from the folder's file times (runs before metrics' wall_s)
    note: str = ""  # why a cell is "another cell"

    def value(self, key: str) -> str | None:
        """The job's override of ``key`` (``strategy``, ``+delay``...), or None."""
        for o in self.overrides:
            k, _, v = o.partition("=")
            if k == key:
                return v
        return None


def _is_hydra(override: str) -> bool:
    key = override.lstrip("+~").partition("=")[0]
    return key == "hydra" or key.startswith(("hydra.", "hydra/"))


def jobs(overrides: list[str]) -> list[list[str]]:
    """The sweep's jobs: each one's overrides, as ``BasicSweeper.sweep`` makes them (the config's
    ``hydra.sweeper.params`` first, the command line's task overrides after, so these win)."""
    parser = OverridesParser.create()
    fixed = [o.input_line for o in parser.parse_overrides(list(overrides)) if not o.is_sweep_override()]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):  # the sweep's master config
        cfg = compose(config_name="evaluate", overrides=fixed, return_hydra_config=True)
    params = [f"{k}={v}" for k, v in (cfg.hydra.sweeper.get("params") or {}).items()]
    parsed = parser.parse_overrides(params + [o for o in overrides if not _is_hydra(o)])
    return BasicSweeper.split_arguments(parsed, None)[0]


def _wall(out_dir: Path, metrics: dict) -> tuple[float | None, bool]:
    if metrics.get("wall_s") is not None:
        return float(metrics["wall_s"]), False
    start = out_dir / ".hydra" / "config.yaml"  # Hydra writes it as the job starts
    if start.exists():
        wall = (out_dir / "metrics.json").stat().st_mtime - start.stat().st_mtime
        if wall > 0:  # else a later sweep's job found the cell finished and kept it, rewriting .hydra
            return wall, True
    return None, False


def cells(overrides: list[str]) -> list[Cell]:
    """Every job of the sweep ``overrides`` describes, with its state on disk."""
    hydra_overrides = [o for o in overrides if _is_hydra(o)]
    out, previous = [], HydraConfig.instance().cfg
    try:
        for job in jobs(overrides):
            with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
                cfg = compose(config_name="evaluate", overrides=hydra_overrides + job, return_hydra_config=True)
            sweep_dir = OmegaConf.to_container(cfg.hydra.sweep, resolve=False)["dir"]
            if "${now:" in str(sweep_dir):
                raise ValueError(f"hydra.sweep.dir is {sweep_dir!r}, a new folder each run: name the sweep's folder "
                                 "(an experiment's hydra.sweep.dir, or hydra.sweep.dir=... on the command line).")
            HydraConfig.instance().set_config(cfg)  # resolves ${hydra:job.override_dirname} in the subdir
            cfg_sweep = str(cfg.hydra.sweep.dir)
            folder = Path(cfg_sweep) / str(cfg.hydra.sweep.subdir)
            with open_dict(cfg):
                cfg.out_dir = str(folder)
                del cfg["hydra"]
            identity = run_cell(validate(cfg))  # a bad config raises here
            cell = Cell(list(job), folder, Path(cfg_sweep), "missing")
            try:
                metrics = finished(folder, identity)
            except ValueError as e:  # metrics.json of another cell
                cell.state, cell.note = "another cell", str(e)
            else:
                if metrics is not None:
                    cell.state, cell.metrics = "finished", metrics
                    cell.wall_s, cell.wall_from_files = _wall(folder, metrics)
                elif (folder / ".hydra").exists():
                    cell.state = "started"
            out.append(cell)
    finally:
        HydraConfig.instance().cfg = previous
    return out


@dataclass
class Condition:
    """One condition of a sweep narrowed by its calibration (:func:`calibrated`)."""
    overrides: list[str]  # the condition's overrides (the jobs' own, but the strategy and the experiment)
    calibration: list[Cell]  # its calibration cells
    s_best: str | None  # the strategy chosen on them; None until every one has finished
    cells: list[Cell]  # its evaluation cells kept: s_best's (once chosen) and the strategies not calibrated
    strategies: list[str]  # every strategy of the sweep, in its order


def _key(override: str) -> str:
    return override.partition("=")[0]


def _condition(cell: Cell) -> tuple[str, ...]:
    return tuple(sorted(o for o in cell.overrides if _key(o).lstrip("+~") not in (COLUMN, "experiment")))


def calibration_overrides(overrides: list[str], calibration: list[str]) -> list[str]:
    """The calibration sweep's overrides: ``overrides`` without the strategy, each replaced by the
    one of ``calibration`` with the same key, then the rest of ``calibration``."""
    given = {_key(o).lstrip("+~"): o for o in calibration}
    kept = [given.pop(_key(o).lstrip("+~"), o) for o in overrides if _key(o).lstrip("+~") != COLUMN]
    return kept + list(given.values())


def calibrated(overrides: list[str], calibration: list[str]) -> list[Condition]:
    """The sweep ``overrides`` narrowed by its calibration sweep (:func:`calibration_overrides`):
    per condition, the evaluation cells of the strategies the calibration does not sweep and, once
    every calibration cell of the condition has finished, the one of its best fixed horizon."""
    found, cal = cells(overrides), cells(calibration_overrides(overrides, calibration))
    swept = {c.value(COLUMN) for c in cal}
    if not cal:
        raise ValueError(f"the calibration overrides {calibration} describe no job.")
    out = []
    for condition in dict.fromkeys(_condition(c) for c in found):
        ours = [c for c in found if _condition(c) == condition]
        theirs = [c for c in cal if _condition(c) == condition]
        if not theirs:
            raise ValueError(f"the calibration sweep ({' '.join(calibration)}) has no cell of the condition "
                             f"{' '.join(condition) or '(all)'}: its conditions are "
                             f"{sorted({' '.join(_condition(c)) for c in cal})}.")
        best = None
        if all(c.state == "finished" for c in theirs):
            runs = load_runs([c.out_dir for c in theirs])
            chosen = _best_fixed(runs, _stage_names(runs)[0])
            if chosen is None:
                raise ValueError(f"the calibration cells of {' '.join(condition)} hold no fixed horizon: "
                                 f"{sorted(c.value(COLUMN) for c in theirs)}.")
            best = next(c.value(COLUMN) for c in theirs if c.out_dir == Path(chosen["dirs"][0]))
        kept = [c for c in ours if c.value(COLUMN) not in swept or c.value(COLUMN) == best]
        out.append(Condition(list(condition), theirs, best, kept, list(dict.fromkeys(c.value(COLUMN) for c in found))))
    return out


def calibrated_report(overrides: list[str], conditions: list[Condition]) -> str:
    """:func:`report` of the cells :func:`calibrated` keeps, then s_best per condition and the
    ``tdhd_rl.evaluate`` command of each condition's cells still to run."""
    kept = [c for cond in conditions for c in cond.cells]
    lines = [report(overrides, kept, conditions[0].strategies if conditions else None).rstrip("\n"), "",
             "s_best per condition, chosen on its calibration cells (SR_e2e, then the stage rates, then the "
             "shorter horizon):", ""]
    rows, commands = [], []
    for cond in conditions:
        done = sum(c.state == "finished" for c in cond.calibration)
        started = sum(c.state == "started" for c in cond.calibration)
        todo = [c.value(COLUMN) for c in cond.cells if c.state != "finished"]
        rows.append([" ".join(cond.overrides) or "(all)",
                     f"{done} of {len(cond.calibration)}" + (f" ({started} started)" if started else ""),
                     "not yet (calibration unfinished)" if cond.s_best is None else cond.s_best
                     + ("" if any(c.value(COLUMN) == cond.s_best for c in cond.cells) else " (not in this sweep's strategies)"),
                     ", ".join(todo) or "-"])
        if todo:
            named = {_key(o).lstrip("+~") for o in cond.overrides} | {COLUMN}
            commands.append(" ".join(["python -m tdhd_rl.evaluate",
                                      *(o for o in overrides if _key(o).lstrip("+~") not in named),
                                      *cond.overrides, f"{COLUMN}={','.join(todo)}"]))
    lines += markdown_table(["condition", "calibration cells finished", "s_best", "evaluation cells to run"], rows)
    if commands:
        lines += ["", "To run them (s_best's cell once the condition's calibration has finished):", "", "```bash",
                  *commands, "```"]
    return "\n".join(lines) + "\n"


def time_left(found: list[Cell]) -> float | None:
    """Seconds of one job for the cells not finished: each at the median wall time of its
    strategy's finished cells (of every finished cell where its strategy has none); None where
    no cell has finished."""
    walls = [c.wall_s for c in found if c.wall_s is not None]
    if not walls:
        return None
    per = {}
    for c in found:
        if c.wall_s is not None:
            per.setdefault(c.value(COLUMN), []).append(c.wall_s)
    overall = statistics.median(walls)
    return sum(statistics.median(per[c.value(COLUMN)]) if c.value(COLUMN) in per else overall
               for c in found if c.state != "finished")


def _row_label(cell: Cell, excluded: set[str]) -> str:
    return ", ".join(o for o in cell.overrides if o.partition("=")[0] not in excluded) or "(all)"


def _entry(cell: Cell) -> str:
    if cell.state != "finished":
        return {"missing": "·", "started": "started", "another cell": "another cell"}[cell.state]
    e2e = cell.metrics["rates"]["e2e"]
    wall = "" if cell.wall_s is None else f", {cell.wall_s / 60:.0f} min"
    return f"{100 * e2e['value']:.0f} (n = {e2e['trials']}{wall})"


def report(overrides: list[str], found: list[Cell] | None = None, columns: list[str] | None = None) -> str:
    """The sweep's cells as markdown: a grid of SR_e2e (%) per swept condition and strategy
    (``·``: to run; the strategies in ``columns``' order where given, else the cells'), then the
    counts and the time left."""
    found = cells(overrides) if found is None else found
    if not found:
        raise ValueError(f"the overrides {overrides} describe no job.")
    # rows: what varies between jobs other than the strategy; the experiment and the like are the same in all
    varies = {o.partition("=")[0] for c in found for o in c.overrides} - {COLUMN}
    same = {k for k in varies if len({c.value(k) for c in found}) == 1}
    present = {c.value(COLUMN) for c in found}
    columns = [c for c in dict.fromkeys([*(columns or []), *(c.value(COLUMN) for c in found)]) if c in present]
    rows: dict[str, dict] = {}
    for c in found:
        rows.setdefault(_row_label(c, same | {COLUMN}), {})[c.value(COLUMN)] = c
    sweep_dir = found[0].sweep_dir
    counts = {s: sum(c.state == s for c in found) for s in STATES}
    lines = [f"# {sweep_dir}: {counts['finished']} of {len(found)} cells finished"
             + "".join(f", {counts[s]} {s}" for s in STATES[1:] if counts[s] and s != "missing")
             + f", {len(found) - counts['finished']} to run", "",
             f"SR_e2e in % (trials, the cell's wall time); `·`: not run. Sweep: {' '.join(overrides)}", ""]
    lines += markdown_table(["condition", *map(str, columns)], [
        [label, *(_entry(by_column[c]) if c in by_column else "" for c in columns)] for label, by_column in rows.items()])
    walls = [c for c in found if c.wall_s is not None]
    untimed = sum(c.state == "finished" and c.wall_s is None for c in found)
    if walls:
        from_files = sum(c.wall_from_files for c in walls)
        lines += ["", f"Finished: {sum(c.wall_s for c in walls) / 3600:.1f} h of job time over {len(walls)} cells, "
                      f"a median {statistics.median(c.wall_s for c in walls) / 60:.1f} min a cell"
                  + (f" ({from_files} of them from their folders' file times, run before metrics "
                     "recorded wall_s)" if from_files else "") + "."]
    if untimed:
        lines += ["", f"{untimed} finished cells have no wall time: run before metrics recorded wall_s, and "
                      "kept by a later sweep, whose job rewrote their .hydra folder."]
    left = time_left(found)
    if counts["finished"] < len(found):
        lines += ["", f"To run: {len(found) - counts['finished']} cells"
                  + ("" if left is None else f", about {left / 3600:.1f} h of one job at the finished cells' "
                     "median per strategy (n jobs side by side: about that / n, where the cores allow)")
                  + ". The same command of tdhd_rl.evaluate runs them and keeps the finished ones."]
    others = [c for c in found if c.state == "another cell"]
    for c in others:
        lines += ["", f"- {c.out_dir}: {c.note}"]
    return "\n".join(lines) + "\n"


def overview(experiments: list[str], overrides: list[str] = ()) -> str:
    """One row per experiment (``conf/experiment/<name>.yaml``, with ``overrides`` on each): its
    sweep folder, cells finished of all, the job time they took and the time left (markdown)."""
    table = []
    hours = {"done": 0.0, "left": 0.0}
    for name in experiments:
        found = cells([f"+experiment={name}", *overrides])
        done = sum(c.wall_s or 0.0 for c in found) / 3600
        todo = sum(c.state != "finished" for c in found)
        left = time_left(found) if todo else 0.0
        hours["done"] += done
        hours["left"] += (left or 0.0) / 3600
        timed = sum(c.wall_s is not None for c in found)
        table.append([name, str(found[0].sweep_dir), f"{len(found) - todo} of {len(found)}", f"{done:.1f} ({timed})",
                      str(todo), "? (no cell finished)" if left is None else f"{left / 3600:.1f}"])
    table.append(["all", "", "", f"{hours['done']:.1f}", "", f"{hours['left']:.1f} (where known)"])
    return "\n".join(markdown_table(["experiment", "folder", "cells finished", "their job time, h (cells timed)", "to run",
                                      "time left, one job (h)"], table)) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", help="tdhd_rl.evaluate's overrides of the sweep "
                                                     "(e.g. +experiment=study_tissue_image +delay=d0)")
    parser.add_argument("--experiments", default=None,
                        help="comma-separated conf/experiment names: one row each (the overrides apply to each)")
    parser.add_argument("--out", type=Path, default=None, help="write the report here too (markdown)")
    parser.add_argument("--json", type=Path, default=None, help="each cell's overrides, folder, state and wall time")
    parser.add_argument("--calibration", nargs="+", default=None, metavar="OVERRIDE",
                        help="the calibration sweep's overrides in place of the sweep's (e.g. "
                             "+experiment=study_needle_calibration): keep each condition's s_best of the fixed "
                             "horizons it sweeps, and print the commands of the cells left")
    args = parser.parse_args(argv)
    if args.experiments:
        text = overview([e for e in args.experiments.split(",") if e], args.overrides)
        print(text, end="")
        if args.out:
            args.out.write_text(text)
        return
    if not args.overrides:
        parser.error("name the sweep's overrides (e.g. +experiment=study_needle), or --experiments.")
    if args.calibration:
        conditions = calibrated(args.overrides, args.calibration)
        found = [c for cond in conditions for c in cond.cells]
        text = calibrated_report(args.overrides, conditions)
    else:
        found = cells(args.overrides)
        text = report(args.overrides, found)
    print(text, end="")
    if args.out:
        args.out.write_text(text)
    if args.json:
        args.json.write_text(json.dumps([{"overrides": c.overrides, "out_dir": str(c.out_dir), "state": c.state,
                                          "wall_s": c.wall_s, "wall_from_files": c.wall_from_files}
                                         for c in found], indent=2))


if __name__ == "__main__":
    main()
