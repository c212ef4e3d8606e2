"""The study's report: ``python -m tdhd_rl.study <dir> [<dir> ...] --out-dir <dir> [--level needle_slip]``.

Reads the evaluation runs of the study's cells (``conf/experiment/study_*.yaml``: one folder
per cell, from one machine or several) and writes into ``--out-dir``:

- ``tables.md``: :func:`tdhd_rl.summarize.summarize`'s Table I and one Table II per
  checkpoint and condition (s_best chosen on the calibration seeds, reported on the
  evaluation seeds; the paper's choice on the reported trials beside it), and every strategy
  against its s_best with Holm's adjustment over the report's comparisons, and pooled over
  its conditions;
- ``pareto.png``: SR_e2e against policy calls per episode, a panel per condition
  (:func:`tdhd_rl.summarize.plot_pareto`);
- ``delay.png``: SR_e2e against the inference delay (d = 0, 3 hold, 3 concurrent, then any other), a panel per
  disturbance setting (and jaw hold, where the closures were held), a line per strategy;
- ``level.png`` (with ``--level <disturbance>``): SR_e2e against that disturbance's level;
- ``events.png``: TDHD's executed length and divergence around each stage's contact event
  (the control step at which the stage's predicate first held: the grasp, the lift, the
  handover, the cut), from the episodes of the TDHD runs;
- ``forest.png`` (where a strategy has two or more conditions with a chosen s_best): each
  strategy's SR_e2e minus s_best's per condition and pooled over them
  (:func:`tdhd_rl.summarize.pooled`, Mantel-Haenszel).
"""
from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from tdhd_rl._io import write_text_atomic
from tdhd_rl.summarize import (_is_tdhd, comparisons, error_bar, load_runs, plot_pareto, pooled, save_png,
                               strategy_label, summarize)

__all__ = ["delay_panels", "event_profile", "plot_delay", "plot_events", "plot_forest", "plot_level", "write_study"]

DELAYS = ("hold d=0", "", "hold d=3", "concurrent d=3")  #: the delay labels in plotting order ("": d=1 hold)


def _figure(n: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(1, n, figsize=(5.5 * n, 3.8), squeeze=False)


def _styles(runs: list[dict]) -> dict:
    """A line style per strategy, the same in every panel: TDHD a red star, the others by name."""
    names = sorted({strategy_label(r) for r in runs})
    others = [n for n in names if "TDHD" not in n]
    return {n: (dict(marker="*", ms=11, color="C3") if "TDHD" in n else
                dict(marker="o", color=f"C{[0, 1, 2, 4, 5, 6, 7, 8, 9][others.index(n) % 9]}")) for n in names}


def delay_panels(runs: list[dict]) -> dict[str, dict]:
    """The evaluation runs of :func:`plot_delay` by panel: ``{title: {"delays": [latency model,
    ...], "lines": {strategy: {x: run}}}}``, a panel per (env, disturbances, jaw hold), x the
    index of the run's latency model in the panel's ``delays`` (:data:`DELAYS` order, any other
    latency model after them in the order the runs give)."""
    evaluation = [r for r in runs if r["split"] == "evaluation"]
    groups = defaultdict(list)
    for r in evaluation:
        hold = f"jaw hold {r['jaw_hold']}" if r.get("jaw_hold") else ""
        title = ", ".join(x for x in (r["env"], r["disturbances"] or "no disturbances", hold) if x)
        groups[title].append(r)
    panels = {}
    for title, panel in groups.items():
        seen = list(dict.fromkeys(r["latency_model"] for r in panel))
        delays = [d for d in DELAYS if d in seen] + [d for d in seen if d not in DELAYS]
        lines = defaultdict(dict)
        for r in panel:
            lines[strategy_label(r)][delays.index(r["latency_model"])] = r
        panels[title] = {"delays": delays, "lines": dict(lines)}
    return panels


def plot_delay(runs: list[dict], path: str | Path) -> Path:
    """SR_e2e against the inference delay, one panel per (env, disturbances, jaw hold), one line
    per strategy (each fixed horizon, TDHD, the other strategies; a strategy's colour is the same
    in every panel); Wilson 95% bars."""
    panels = delay_panels(runs)
    if not panels:
        raise ValueError("no evaluation runs to plot.")
    styles = _styles([r for r in runs if r["split"] == "evaluation"])
    fig, axes = _figure(len(panels))
    for ax, (title, panel) in zip(axes[0], panels.items()):
        delays = panel["delays"]
        for i, (name, points) in enumerate(sorted(panel["lines"].items())):
            xs = sorted(points)
            style = styles[name]
            ax.plot([x + 0.03 * i for x in xs], [100 * points[x]["rates"]["e2e"]["value"] for x in xs], "-",
                    alpha=0.6, label=name, **style)
            for x in xs:
                ax.errorbar([x + 0.03 * i], [100 * points[x]["rates"]["e2e"]["value"]],
                            yerr=error_bar(points[x]["rates"]["e2e"]), capsize=2, ls="none", color=style["color"])
        ax.set_xticks(range(len(delays)), [d or "hold d=1" for d in delays])
        ax.set(title=title, xlabel="inference delay (latency model)", ylabel="SR_e2e (%)", ylim=(-3, 103))
        ax.legend(fontsize=6)
    return save_png(fig, path)


def plot_level(runs: list[dict], level: str, path: str | Path) -> Path:
    """SR_e2e against the level of one disturbance (``env.disturbances.<level>`` of each run),
    one line per strategy, a panel per (env, delay); Wilson 95% bars."""
    evaluation = [r for r in runs if r["split"] == "evaluation" and level in r["disturbance_values"]]
    if not evaluation:
        raise ValueError(f"no evaluation run records the disturbance {level!r} (env.disturbances.{level}).")
    panels = list(dict.fromkeys((r["env"], r["delay"]) for r in evaluation))
    styles = _styles(evaluation)
    fig, axes = _figure(len(panels))
    for ax, (env, delay) in zip(axes[0], panels):
        lines = defaultdict(list)
        for r in evaluation:
            if (r["env"], r["delay"]) == (env, delay):
                lines[strategy_label(r)].append((float(r["disturbance_values"][level]), r))
        for name, points in sorted(lines.items()):
            points.sort(key=lambda p: p[0])
            style = styles[name]
            xs, ys = [p[0] for p in points], [100 * p[1]["rates"]["e2e"]["value"] for p in points]
            ax.plot(xs, ys, "-", alpha=0.6, label=name, **style)
            ax.errorbar(xs, ys, yerr=np.concatenate([error_bar(p[1]["rates"]["e2e"]) for p in points], axis=1),
                        capsize=2, ls="none", color=style["color"])
        ax.set(title=f"{env}, {delay or 'hold d=1'}", xlabel=f"env.disturbances.{level}", ylabel="SR_e2e (%)",
               ylim=(-3, 103))
        ax.legend(fontsize=6)
    return save_png(fig, path)


def event_profile(run_dir: str | Path, window: int = 60, bin_steps: int = 5) -> dict:
    """Executed length and divergence of one evaluation run's chunks around each stage's
    contact event: for every episode and stage whose predicate held at step ``e``
    (episodes.csv's ``<stage>_step``), the chunks that start within ``window`` steps of ``e``,
    binned by ``start_step - e``. Returns ``{stage: {"offset", "exec_len", "statistic",
    "chunks"}}`` (bin centres, the bins' mean executed length and mean per-chunk statistic
    (the strategy's divergence averaged over the chunk's steps), chunks per bin)."""
    run_dir = Path(run_dir)
    episodes = list(csv.DictReader((run_dir / "episodes.csv").read_text().splitlines()))
    chunks = list(csv.DictReader((run_dir / "chunks.csv").read_text().splitlines()))
    statistic_name = json.loads((run_dir / "metrics.json").read_text())["statistic"]
    statistic = np.load(run_dir / f"{statistic_name}.npy")  # [chunks, H], the rows of chunks.csv
    if len(statistic) != len(chunks):
        raise ValueError(f"{run_dir}: {len(chunks)} chunks in chunks.csv but {len(statistic)} rows in {statistic_name}.npy.")
    stages = [k[:-len("_step")] for k in (episodes[0] if episodes else {}) if k.endswith("_step")]
    if not stages:
        raise ValueError(f"{run_dir}/episodes.csv has no <stage>_step columns: re-run tdhd_rl.evaluate.")
    edges = np.arange(-window, window + bin_steps, bin_steps)
    out = {}
    with np.errstate(all="ignore"):
        per_chunk = np.nanmean(np.where(np.isfinite(statistic), statistic, np.nan), axis=1)
    for stage in stages:
        events = {int(ep["episode"]): int(ep[f"{stage}_step"]) for ep in episodes if ep[f"{stage}_step"] != ""}
        offsets, lens, stats = [], [], []
        for c, value in zip(chunks, per_chunk):
            event = events.get(int(c["episode"]))
            if event is not None and -window <= int(c["start_step"]) - event < window:
                offsets.append(int(c["start_step"]) - event)
                lens.append(int(c["exec_len"]))
                stats.append(value)
        which = np.digitize(offsets, edges) - 1
        out[stage] = {
            "offset": (edges[:-1] + bin_steps / 2).tolist(),
            "exec_len": [float(np.mean(np.array(lens)[which == b])) if (which == b).any() else None
                         for b in range(len(edges) - 1)],
            "statistic": [float(np.nanmean(np.array(stats)[which == b])) if (which == b).any() else None
                          for b in range(len(edges) - 1)],
            "chunks": [int((which == b).sum()) for b in range(len(edges) - 1)],
        }
    return out


def _has_events(run_dir: Path) -> bool:
    """Whether a run folder's episodes.csv has the contact-event columns (``<stage>_step``)."""
    path = run_dir / "episodes.csv"
    if not (path.exists() and (run_dir / "chunks.csv").exists()):
        return False
    with path.open() as f:
        return "_step" in f.readline()


def _event_folders(runs: list[dict]) -> list[tuple[Path, dict]]:
    """``(run folder, run)`` of every TDHD evaluation folder with contact-event columns."""
    return [(d, r) for r in runs if _is_tdhd(r) and r["split"] == "evaluation" for d in r["dirs"] if _has_events(d)]


def plot_events(runs: list[dict], path: str | Path, folders: list[tuple[Path, dict]] | None = None) -> Path:
    """:func:`event_profile` of every TDHD evaluation run among ``runs`` (:func:`load_runs`'s):
    a column per run folder (its env and condition), executed length (top) and mean divergence
    (bottom) against the chunk's start relative to each stage's contact event (``folders``:
    :func:`_event_folders` of ``runs``, when already found)."""
    folders = _event_folders(runs) if folders is None else folders
    if not folders:
        raise ValueError("no TDHD evaluation run with per-stage event steps (episodes.csv <stage>_step) to plot.")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(folders), figsize=(4.6 * len(folders), 6.2), squeeze=False)
    for col, (run_dir, r) in enumerate(folders):
        profile = event_profile(run_dir)
        for i, (stage, p) in enumerate(profile.items()):
            keep = [j for j, n in enumerate(p["chunks"]) if n >= 3]  # bins with a few chunks
            xs = [p["offset"][j] for j in keep]
            axes[0, col].plot(xs, [p["exec_len"][j] for j in keep], "o-", ms=3, color=f"C{i}", label=f"{stage} event")
            axes[1, col].plot(xs, [p["statistic"][j] for j in keep], "o-", ms=3, color=f"C{i}", label=f"{stage} event")
        condition = ", ".join(x for x in (r["latency"], r["disturbances"]) if x) or "hold d=1"  # RTC included
        axes[0, col].set(title=f"{r['env']}, {condition}", ylabel="executed length (steps)")
        axes[1, col].set(xlabel="chunk start - event step (control steps)", ylabel=f"mean {r['statistic']} per chunk",
                         yscale="log")
        for ax in axes[:, col]:
            ax.axvline(0, color="k", lw=0.6)
            ax.legend(fontsize=6)
    return save_png(fig, path)


def plot_forest(runs: list[dict], path: str | Path, rows: list[dict] | None = None) -> Path:
    """Each strategy's SR_e2e minus its s_best's, in points: a dot with its 95% interval per
    condition (Wald) and the Mantel-Haenszel pooled difference as a diamond (:func:`pooled`'s
    rows, the smallest p first, from the top). Left of zero: below the best fixed horizon."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tdhd_rl.metrics import mantel_haenszel

    rows = sorted(pooled(comparisons(runs)) if rows is None else rows, key=lambda r: r["p"])
    if not rows:
        raise ValueError("no strategy has two or more conditions with an s_best chosen among several fixed horizons.")
    fig, ax = plt.subplots(figsize=(10, 1.2 + 0.55 * len(rows)))
    for y, row in enumerate(reversed(rows)):
        for i, c in enumerate(row["rows"]):
            a, b = c["run"]["rates"]["e2e"], c["s_best"]["rates"]["e2e"]
            one = mantel_haenszel([(a["successes"], a["trials"], b["successes"], b["trials"])])
            dy = 0.3 * ((i + 0.5) / len(row["rows"]) - 0.5)
            lo, hi = one["ci95"]
            ax.errorbar([100 * one["risk_difference"]], [y + 0.15 + dy], xerr=[[100 * (one["risk_difference"] - lo)],
                        [100 * (hi - one["risk_difference"])]], fmt="o", ms=3, color="0.55", lw=0.8)
        lo, hi = row["ci95"]
        ax.fill([100 * lo, 100 * row["risk_difference"], 100 * hi, 100 * row["risk_difference"]],
                [y - 0.2, y - 0.05, y - 0.2, y - 0.35], color="C3" if row["p"] < 0.05 else "C0")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([f"{Path(r['checkpoint']).stem}: {r['strategy']} ({len(r['rows'])} conditions, p = {r['p']:.2g})"
                        for r in reversed(rows)], fontsize=8)
    ax.set_xlabel("SR_e2e minus s_best's (points); grey: per condition; diamond: pooled, red: CMH p < 0.05")
    fig.suptitle("Each strategy against the best fixed horizon of each condition")
    return save_png(fig, path)


def write_study(roots, out_dir: str | Path, level: str | None = None) -> dict:
    """Every table and plot of the study (the module docstring) into ``out_dir``; returns the
    paths written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = load_runs(roots)  # read once, for every table and plot
    written = {"tables": out_dir / "tables.md"}
    write_text_atomic(written["tables"], summarize(roots, runs=runs))
    written["pareto"] = plot_pareto(roots, out_dir / "pareto.png", runs=runs)
    written["delay"] = plot_delay(runs, out_dir / "delay.png")
    if level:
        written["level"] = plot_level(runs, level, out_dir / "level.png")
    folders = _event_folders(runs)
    if folders:
        written["events"] = plot_events(runs, out_dir / "events.png", folders)
    together = pooled(comparisons(runs))
    if together:
        written["forest"] = plot_forest(runs, out_dir / "forest.png", together)
    return written


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path, nargs="+", help="folders of the study's runs (several machines' are merged)")
    parser.add_argument("--out-dir", type=Path, required=True)
    parser.add_argument("--level", default=None, help="a disturbance (env.disturbances.<name>) to plot SR_e2e against")
    args = parser.parse_args(argv)
    for name, path in write_study(args.root, args.out_dir, args.level).items():
        print(f"{name}: {path}")


if __name__ == "__main__":
    main()
