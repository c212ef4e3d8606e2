"""Merge evaluation runs into the paper's tables: ``python -m tdhd_rl.summarize <dir> [<dir> ...] [--out table.md] [--plot sweep.png] [--pareto pareto.png]``.

Finds every ``metrics.json`` under the folders (Hydra multirun folders, any tree of evaluation
outputs, several machines' output folders) and pools the runs of the same cell (env,
checkpoint, strategy, latency model, disturbances, split) — e.g. the seeds of a sweep — by
adding their successes and trials. Writes Markdown:

- **Table I** (methods x stages): a row per policy and execution (``pi0 + fixed s=25``,
  ``pi0 + TDHD``), the per-stage rates, the total (SR_e2e) and the conditional rates;
- **Table II** (ablation on execution strategies), one per checkpoint and condition (latency
  model and delay, disturbances): Fixed s_max, Fixed s_best, TDHD and any other strategy
  evaluated (a row per run, named by its class and config name), per stage, with SR_e2e,
  Fisher's exact p-value of its difference from s_best, and what the execution cost: policy
  calls (chunks) per episode, episode duration, the jerk of the commanded positions at chunk
  switches, the steps the safety layer clamped. s_best is the fixed horizon with the best
  SR_e2e (then the best stage rates) on the *calibration* runs of that checkpoint and condition
  (``split=calibration``: other seeds) where there are any, reported on the evaluation trials,
  with the best on the evaluation trials themselves (the paper's choice) beside it, labelled;
  without calibration runs, the best on the evaluation trials;
- the full list of runs, with mean executed lengths;
- every strategy but the plain fixed horizons against its s_best (:func:`comparisons`), the
  smallest p first, with Holm's adjustment over all of these comparisons: the report's family of
  tests, so that one small p among many is read as such;
- each strategy against its s_best pooled over the conditions run (:func:`pooled`: the
  Mantel-Haenszel difference with its 95% interval and the Cochran-Mantel-Haenszel test, a
  stratum per condition), where one condition's trials are too few to show a gain of the size
  the paper reports; then the same per stage and conditional rate (where the difference arises).

Every rate carries its Wilson 95% interval and trial count. A run's strategy (which kind, its
``s`` or ``s_max``) is read from the config it ran with: the ``strategy_config`` that
``tdhd_rl.evaluate`` writes into ``metrics.json``, or else the Hydra config saved beside it
(``.hydra/config.yaml`` of the run).
"""
from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

from tdhd_rl._io import atomic_path, write_text_atomic
from tdhd_rl.metrics import Rate, fisher_exact_p, holm_adjust, mantel_haenszel

__all__ = ["comparisons", "error_bar", "load_runs", "markdown_table", "plot_pareto", "plot_sweep", "pooled", "save_png",
           "strategy_label", "summarize"]


def _cell(rate: dict) -> str:
    lo, hi = rate["ci95"]
    return f"{100 * rate['value']:.1f} [{100 * lo:.0f}-{100 * hi:.0f}] (n={rate['trials']})" if rate["trials"] else "-"


def _strategy_config(path: Path, metrics: dict) -> dict:
    """The strategy config a run's ``metrics.json`` (at ``path``) was evaluated with."""
    if metrics.get("strategy_config"):
        return metrics["strategy_config"]
    saved = path.parent / ".hydra" / "config.yaml"
    if saved.exists():
        from omegaconf import OmegaConf

        strategy = OmegaConf.load(saved).get("strategy")
        if strategy is not None:
            return OmegaConf.to_container(strategy, resolve=True)
    raise ValueError(f"{path}: no strategy_config in it and no Hydra config ({saved}) beside it: cannot tell "
                     f"which strategy the run used; re-run python -m tdhd_rl.evaluate.")


def _pooled(ms: list[dict], key: str) -> float | None:
    """The episode-weighted mean of a per-episode mean ``key`` over runs (None where none has it)."""
    pairs = [(m[key], m["episodes"]) for m in ms if m.get(key) is not None and m.get("episodes")]
    return sum(v * n for v, n in pairs) / sum(n for _, n in pairs) if pairs else None


def _latency(metrics: dict) -> str:
    """How a run executed chunks beside its strategy: "" for evaluate's default (the arm holds one
    step during inference), else ``"hold d=3"``, e.g. ``"concurrent d=1 + RTC"``, ``"concurrent d=1 + RTC (zeros mask, beta=1)"``
    (``latency``, ``hold_steps``, ``rtc`` of its metrics.json: the schedule and beta where they are
    not the paper's), with ``"jaw hold 6"`` after it where closing jaw commands were held
    (``jaw_hold``): ``"jaw hold 6"``, ``"hold d=3, jaw hold 6"``."""
    label = _delay(metrics)
    hold = int(metrics.get("jaw_hold") or 0)
    return ", ".join(x for x in (label, f"jaw hold {hold}" if hold else "") if x)


def _delay(metrics: dict) -> str:
    """:func:`_latency` without the jaw hold: the latency model and real-time chunking."""
    latency = metrics.get("latency") or "hold"
    rtc = bool((metrics.get("rtc") or {}).get("enabled"))
    if latency == "hold" and not rtc and metrics.get("hold_steps") in (None, 1):
        return ""  # evaluate's default (runs before the latency models have no hold_steps recorded)
    if not rtc:
        return f"{latency} d={metrics.get('hold_steps')}"
    options, extra = metrics["rtc"], []
    if options.get("schedule", "exp") != "exp":
        extra.append(f"{options['schedule']} mask")
    if options.get("max_guidance_weight", 5.0) != 5.0:
        extra.append(f"beta={options['max_guidance_weight']:g}")
    return f"{latency} d={metrics.get('hold_steps')} + RTC" + (f" ({', '.join(extra)})" if extra else "")


def _disturbances(metrics: dict) -> str:
    """A run's disturbances by name ("" for none: evaluate's default): the ``disturbances_name``
    evaluate records (``eval``, ``none + env.disturbances.needle_slip=0.04``), or, for runs
    before it, "disturbed" where any disturbance was on."""
    name = metrics.get("disturbances_name")
    if name is not None:
        return "" if name == "none" else f"disturbances {name}"
    values = {k: v for k, v in (metrics.get("disturbances") or {}).items() if k != "slip_angle"}
    return "disturbed" if any(values.values()) else ""


def _condition(run: dict) -> str:
    """The conditions a run ran under beside its strategy, without real-time chunking (which
    is part of the execution): ``"hold d=3, disturbances eval"``; "" for evaluate's defaults."""
    return ", ".join(x for x in (run.get("delay", ""), run.get("disturbances", "")) if x)


def _label(run: dict, name: str) -> str:
    extra = ", ".join(x for x in (run.get("latency", ""), run.get("disturbances", "")) if x)
    return f"{name}, {extra}" if extra else name


def _kind(config: dict) -> str:
    return str(config.get("_target_", "")).rsplit(".", 1)[-1]


def _fixed_s(run: dict) -> int | None:
    """``s`` of a fixed-horizon run, None for any other strategy."""
    config = run["strategy_config"]
    return int(config["s"]) if _kind(config) == "FixedHorizon" else None


def _is_tdhd(run: dict) -> bool:
    return _kind(run["strategy_config"]) == "TDHDTransform"


def _roots(root) -> list[Path]:
    return [Path(r) for r in ([root] if isinstance(root, (str, Path)) else root)]


def _order(group) -> tuple:
    (env, checkpoint, strategy, latency, disturbances, split), ms = group
    s = _fixed_s({"strategy_config": ms[0]["strategy_config"]})
    return env, checkpoint, split, latency, disturbances, s is None, s or 0, strategy


def load_runs(root: str | Path | list) -> list[dict]:
    """The runs under ``root`` (a folder, or several: e.g. the output folders of several
    machines), pooled per (env, checkpoint, strategy, latency model, disturbances, split), in a
    stable order."""
    paths = sorted(p for r in _roots(root) for p in r.rglob("metrics.json"))
    if not paths:
        raise FileNotFoundError(f"no metrics.json under {', '.join(map(str, _roots(root)))}.")
    groups = defaultdict(list)
    for path in paths:
        m = json.loads(path.read_text())
        m["strategy_config"] = _strategy_config(path, m)
        m["dir"] = path.parent
        groups[(m.get("env", ""), m["checkpoint"], m["strategy"], _latency(m), _disturbances(m),
                m.get("split") or "evaluation")].append(m)
    runs = []
    # in a stable order: by cell, the fixed horizons by s (fixed_s5 before fixed_s10)
    for (env, checkpoint, strategy, latency, disturbances, split), ms in sorted(groups.items(), key=_order):
        rates = {}
        for name in dict.fromkeys(k for m in ms for k in m["rates"]):
            rate = Rate(sum(m["rates"][name]["successes"] for m in ms if name in m["rates"]),
                        sum(m["rates"][name]["trials"] for m in ms if name in m["rates"]))
            rates[name] = {"value": rate.value, "successes": rate.successes, "trials": rate.trials, "ci95": rate.interval}
        lens, cut = defaultdict(list), defaultdict(list)
        for m in ms:
            for stage, v in m["mean_exec_len"].items():
                if v is not None:
                    lens[stage].append(v)
            for stage, v in (m.get("truncated_fraction") or {}).items():
                if v is not None:
                    cut[stage].append(v)
        runs.append({
            "env": env, "checkpoint": checkpoint, "strategy": strategy, "latency": latency, "runs": len(ms),
            "delay": _latency({**ms[0], "rtc": {"enabled": False}}), "rtc": bool((ms[0].get("rtc") or {}).get("enabled")),
            # the latency model alone (no RTC, no jaw hold) and the jaw hold, for plots against the delay
            "latency_model": _delay({**ms[0], "rtc": {"enabled": False}}), "jaw_hold": int(ms[0].get("jaw_hold") or 0),
            "disturbances": disturbances, "split": split,
            "disturbance_values": ms[0].get("disturbances") or {},  # the same in every run of the cell
            "dirs": [m["dir"] for m in ms],  # the run folders pooled (episodes.csv, chunks.csv, ...)
            "strategy_config": ms[0]["strategy_config"],
            "policy": ms[0].get("policy") or Path(checkpoint).parent.name,
            "strategy_name": ms[0].get("strategy_name"),
            "statistic": ms[0].get("statistic"),  # what the strategy thresholds (divergence, spread, ...)
            "episodes": sum(m["episodes"] for m in ms), "rates": rates,
            "mean_exec_len": {s: sum(v) / len(v) for s, v in lens.items()},
            "truncated_fraction": {s: sum(v) / len(v) for s, v in cut.items()},
            # task time (env steps per episode, holds and carried steps included) and replans, pooled by episodes
            "mean_steps": _pooled(ms, "mean_steps"),
            "replans_per_episode": _pooled(ms, "replans_per_episode"),
            "mean_duration_s": _pooled(ms, "mean_duration_s"),
            # the jerk at chunk switches and elsewhere, the steps clamped by the safety layer (all flags)
            "jerk_at_switch": _pooled([{**m, "j": (m.get("jerk") or {}).get("at_switch")} for m in ms], "j"),
            "jerk_elsewhere": _pooled([{**m, "j": (m.get("jerk") or {}).get("elsewhere")} for m in ms], "j"),
            "clamped_steps": _pooled([{**m, "c": sum(m["clamped_steps_per_episode"].values())}
                                      for m in ms if m.get("clamped_steps_per_episode") is not None], "c"),
        })
    return runs


def _execution(run: dict) -> str:
    s = _fixed_s(run)
    return _label(run, f"fixed s={s}" if s is not None else ("TDHD" if _is_tdhd(run) else run["strategy"]))


def _stage_names(runs: list[dict]) -> tuple[list[str], list[str]]:
    names = list(dict.fromkeys(k for r in runs for k in r["rates"]))
    stages = [k for k in names if k != "e2e" and "|" not in k]
    return stages, [k for k in names if "|" in k]


def markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table; a ``|`` in a cell (the conditional rates' ``lift|reach``) is escaped."""
    def line(cells: list[str]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    return [line(header), "|" + "---|" * len(header), *map(line, rows)]


def _best_fixed(runs: list[dict], stages: list[str]) -> dict | None:
    """The fixed horizon (without real-time chunking) with the best SR_e2e, then the best stage
    rates, then the shortest s."""
    fixed = [r for r in runs if _fixed_s(r) is not None and not r.get("rtc")]
    if not fixed:
        return None
    return max(fixed, key=lambda r: (r["rates"].get("e2e", {}).get("value", 0.0),
                                     sum(r["rates"][s]["value"] for s in stages if s in r["rates"]),
                                     -_fixed_s(r)))


def _p_vs(run: dict, reference: dict | None, key: str = "e2e") -> str:
    """Fisher's exact two-sided p-value of ``run``'s rate ``key`` against ``reference``'s."""
    if reference is None or reference is run:
        return "-"
    a, b = run["rates"][key], reference["rates"][key]
    if not a["trials"] or not b["trials"]:
        return "-"
    return f"{fisher_exact_p(a['successes'], a['trials'], b['successes'], b['trials']):.2g}"


def _number(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _s_best(ck: list[dict], calibration: list[dict], stages: list[str]) -> tuple[dict | None, dict | None, bool]:
    """``(s_best, the best fixed horizon on ck's own trials, whether s_best was chosen on the
    calibration runs)`` for one checkpoint under one condition: s_best is ``ck``'s run of the
    fixed horizon best on ``calibration`` where there are calibration runs (None if ``ck`` has no
    run of it), else the best on ``ck``'s own trials."""
    on_trials, chosen = _best_fixed(ck, stages), _best_fixed(calibration, stages)
    if chosen is None:
        return on_trials, on_trials, False
    best = next((r for r in ck if _fixed_s(r) == _fixed_s(chosen) and not r.get("rtc")), None)
    return best, on_trials, True


def _calibration_for(everything: list[dict], run: dict) -> list[dict]:
    """The calibration runs of ``run``'s env, checkpoint and condition."""
    return [r for r in everything if r["split"] == "calibration" and r["env"] == run["env"]
            and r["checkpoint"] == run["checkpoint"] and _condition(r) == _condition(run)]


def comparisons(runs: list[dict]) -> list[dict]:
    """Every strategy but the plain fixed horizons (TDHD, the gates, temporal ensembling, the
    real-time chunking rows) against s_best of its checkpoint and condition (:func:`_s_best`,
    on the evaluation trials), among :func:`load_runs`'s ``runs``. One dict per comparison:
    ``run``, ``s_best``, ``calibrated`` (whether s_best was chosen on calibration runs),
    ``fixed_runs`` (how many fixed horizons the condition ran), ``among`` (the horizons s_best was
    chosen among: the calibration runs', or the trials'), ``p`` (Fisher's exact test of
    SR_e2e) and ``p_holm`` (Holm's adjustment over every comparison returned: the report's family)."""
    evaluation = [r for r in runs if r["split"] == "evaluation"]
    out = []
    for env in dict.fromkeys(r["env"] for r in evaluation):
        stages, _ = _stage_names([r for r in runs if r["env"] == env])
        for cell in dict.fromkeys((r["checkpoint"], _condition(r)) for r in evaluation if r["env"] == env):
            ck = [r for r in evaluation if r["env"] == env and (r["checkpoint"], _condition(r)) == cell]
            calibration = _calibration_for(runs, ck[0])
            best, _, calibrated = _s_best(ck, calibration, stages)
            fixed = sum(_fixed_s(r) is not None and not r.get("rtc") for r in ck)  # the horizons it was chosen among
            among = sorted({_fixed_s(r) for r in (calibration if calibrated else ck)
                            if _fixed_s(r) is not None and not r.get("rtc")})
            for run in ck:
                if best is None or (_fixed_s(run) is not None and not run.get("rtc")):
                    continue
                a, b = run["rates"]["e2e"], best["rates"]["e2e"]
                if a["trials"] and b["trials"]:
                    out.append({"run": run, "s_best": best, "calibrated": calibrated, "fixed_runs": fixed, "among": among,
                                "p": fisher_exact_p(a["successes"], a["trials"], b["successes"], b["trials"])})
    for row, adjusted in zip(out, holm_adjust([row["p"] for row in out])):
        row["p_holm"] = adjusted
    return out


def pooled(rows: list[dict]) -> list[dict]:
    """:func:`comparisons`' rows of one checkpoint and strategy pooled over their conditions
    (:func:`~tdhd_rl.metrics.mantel_haenszel`, a stratum per condition): does the strategy beat
    the best fixed horizon on the whole, where no single condition has the trials to say? Only
    conditions whose s_best was chosen among several fixed horizons count (on the calibration
    seeds, or on the trials where those were not run), and only strategies with two or more of
    them. One dict per strategy: ``env``, ``checkpoint``, ``strategy``, ``rows`` (its
    conditions' comparisons), ``calibrated`` (how many chose s_best on calibration seeds), the
    pooled ``successes`` / ``trials`` of the strategy and of its s_best cells, mantel_haenszel's
    ``risk_difference`` / ``ci95`` / ``p`` of SR_e2e, ``p_holm`` over the strategies returned, and
    ``rates``: mantel_haenszel of each stage's and conditional rate (where the difference arises)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for row in rows:  # a strategy is its class and parameters (TDHD with s_max = 15 is not TDHD's config)
        if row["calibrated"] or row["fixed_runs"] > 1:
            run = row["run"]
            groups[(run["env"], run["checkpoint"], str(run["strategy"]), bool(run.get("rtc")))].append(row)
    groups = {k: g for k, g in groups.items() if len(g) >= 2}
    labels = defaultdict(list)
    for key, group in groups.items():
        labels[(key[0], key[1], strategy_label(group[0]["run"]))].append(key)

    def params(repr_: str) -> set[str]:  # "TDHDTransform(s_min=5, s_max=15)" -> {"s_min=5", "s_max=15"}
        return {p.strip() for p in repr_.partition("(")[2].rstrip(")").split(",") if p.strip()}

    out = []
    for (env, checkpoint, repr_, _), group in groups.items():
        strategy = strategy_label(group[0]["run"])
        same = labels[(env, checkpoint, strategy)]
        if len(same) > 1:  # the same kind with other parameters: name the ones that differ
            shared = set.intersection(*(params(k[2]) for k in same))
            strategy = f"{strategy} ({', '.join(sorted(params(repr_) - shared)) or repr_})"
        tables = [(r["run"]["rates"]["e2e"]["successes"], r["run"]["rates"]["e2e"]["trials"],
                   r["s_best"]["rates"]["e2e"]["successes"], r["s_best"]["rates"]["e2e"]["trials"]) for r in group]
        out.append({"env": env, "checkpoint": checkpoint, "strategy": strategy, "rows": group,
                    "calibrated": sum(r["calibrated"] for r in group),
                    "successes": (sum(t[0] for t in tables), sum(t[2] for t in tables)),
                    "trials": (sum(t[1] for t in tables), sum(t[3] for t in tables)),
                    **mantel_haenszel(tables), "rates": _pooled_rates(group)})
    for row, adjusted in zip(out, holm_adjust([row["p"] for row in out])):
        row["p_holm"] = adjusted
    return out


def _pooled_rates(group: list[dict]) -> dict[str, dict]:
    """:func:`~tdhd_rl.metrics.mantel_haenszel` of every rate the runs report (each stage's
    hierarchical rate, the conditional ones), over the conditions where both sides have trials
    of it (a conditional rate has none where no trial reached its condition)."""
    out = {}
    for key in dict.fromkeys(k for r in group for k in r["run"]["rates"]):
        tables = [(a[key]["successes"], a[key]["trials"], b[key]["successes"], b[key]["trials"])
                  for a, b in ((r["run"]["rates"], r["s_best"]["rates"]) for r in group)
                  if key in a and key in b and a[key]["trials"] and b[key]["trials"]]
        if tables:
            out[key] = mantel_haenszel(tables)
    return out


def _pooled_stage_table(rows: list[dict]) -> list[str]:
    """:func:`pooled`'s rows per rate (the stages, then the conditional rates) as Markdown, one
    table per env: where a strategy's difference from s_best arises. Not adjusted: read it as
    the place of the pooled SR_e2e difference above, not as tests of its own."""
    lines = []
    for env in dict.fromkeys(r["env"] for r in rows):
        group = [r for r in rows if r["env"] == env]
        keys = [k for k in dict.fromkeys(k for r in group for k in r["rates"]) if k != "e2e"]
        lines += [f"### Where the pooled difference arises ({env}): each rate's Mantel-Haenszel difference from "
                  "s_best in points [95% CI] and CMH p, not adjusted", ""]
        lines += markdown_table(["checkpoint", "strategy", *keys], [
            [r["checkpoint"], r["strategy"], *(
                (f"{100 * m['risk_difference']:+.1f} [{100 * m['ci95'][0]:+.1f}, {100 * m['ci95'][1]:+.1f}], "
                 f"p {m['p']:.2g}") if (m := r["rates"].get(k)) else "-" for k in keys)]
            for r in sorted(group, key=lambda r: r["p"])]) + [""]
    return lines


def _pooled_table(rows: list[dict]) -> list[str]:
    """:func:`pooled`'s rows as Markdown, the smallest p first."""
    lines = [f"### Each strategy against s_best pooled over its conditions: Mantel-Haenszel, and Holm's "
             f"adjustment over these {len(rows)} strategies", ""]
    return lines + markdown_table(
        ["env", "checkpoint", "strategy", "conditions (s_best on calibration seeds)", "SR_e2e pooled",
         "s_best's pooled", "difference (points) [95% CI]", "p (CMH)", "p (Holm)"], [
            [r["env"], r["checkpoint"], r["strategy"], f"{len(r['rows'])} ({r['calibrated']})",
             f"{100 * r['successes'][0] / r['trials'][0]:.1f} (n={r['trials'][0]})",
             f"{100 * r['successes'][1] / r['trials'][1]:.1f} (n={r['trials'][1]})",
             f"{100 * r['risk_difference']:+.1f} [{100 * r['ci95'][0]:+.1f}, {100 * r['ci95'][1]:+.1f}]",
             f"{r['p']:.2g}", f"{r['p_holm']:.2g}"]
            for r in sorted(rows, key=lambda r: r["p"])]) + [""]


def _chosen(row: dict) -> str:
    """How a :func:`comparisons` row's s_best was chosen."""
    if row["calibrated"]:
        return f"calibration seeds, of s = {', '.join(map(str, row['among']))}"
    return "the one fixed horizon run" if row["fixed_runs"] == 1 else f"best of {row['fixed_runs']} on these trials"


def _comparison_table(rows: list[dict]) -> list[str]:
    """:func:`comparisons`' rows as Markdown, the smallest p first."""
    lines = [f"### Every strategy against s_best: Fisher's exact p of SR_e2e, and Holm's adjustment over these "
             f"{len(rows)} comparisons", ""]
    return lines + markdown_table(
        ["env", "checkpoint", "condition", "strategy", "SR_e2e", "s_best", "s_best's SR_e2e", "p", "p (Holm)"], [
            [r["run"]["env"], r["run"]["checkpoint"], _condition(r["run"]) or "-", strategy_label(r["run"]),
             _cell(r["run"]["rates"]["e2e"]),
             f"s={_fixed_s(r['s_best'])} ({_chosen(r)})",
             _cell(r["s_best"]["rates"]["e2e"]), f"{r['p']:.2g}", f"{r['p_holm']:.2g}"]
            for r in sorted(rows, key=lambda r: r["p"])]) + [""]


def _table_two(ck: list[dict], calibration: list[dict], stages: list[str]) -> list[list[str]]:
    """Table II's rows for one checkpoint under one condition: Fixed s_max, Fixed s_best, TDHD,
    the other strategies, each with SR_e2e's p against s_best and the costs of execution.

    s_best is chosen on the ``calibration`` runs (the same checkpoint and condition on other
    seeds) where there are any, and reported on ``ck``'s trials; the best fixed horizon on
    ``ck``'s own trials (the paper's choice) is shown beside it, labelled."""
    tdhd = [r for r in ck if _is_tdhd(r)]
    s_max = int(tdhd[0]["strategy_config"]["s_max"]) if tdhd else max((_fixed_s(r) or 0) for r in ck)
    best, on_trials, calibrated = _s_best(ck, calibration, stages)
    named = [(r, f"Fixed s_max (s={s_max})") for r in ck if _fixed_s(r) == s_max and not r.get("rtc")]
    if calibrated:
        if best is not None:
            named.append((best, f"Fixed s_best (s={_fixed_s(best)}, chosen on the calibration seeds)"))
        if on_trials is not None:
            named.append((on_trials, f"Fixed s_best on these trials (s={_fixed_s(on_trials)}, the paper's choice)"))
    elif on_trials is not None:
        named.append((on_trials, f"Fixed s_best (s={_fixed_s(on_trials)})"))
    rtc = [r for r in ck if r.get("rtc")]
    named += [(r, f"TDHD ({r['strategy_name'] or 'tdhd'})") for r in tdhd if r not in rtc]
    # the other strategies (agreement gate, denoising-spread gate, temporal ensembling), by kind
    named += [(r, f"{_kind(r['strategy_config'])} ({r['strategy_name'] or r['strategy']})")
              for r in ck if _fixed_s(r) is None and not _is_tdhd(r) and r not in rtc]
    named += [(r, f"{_execution({**r, 'latency': '', 'disturbances': ''})} + RTC") for r in rtc]
    return [[name, *(_cell(r["rates"][s]) for s in [*stages, "e2e"]), _p_vs(r, best),
             _number(r.get("replans_per_episode"), ".1f"), _number(r.get("mean_duration_s"), ".1f"),
             _number(r.get("jerk_at_switch"), ".0f"), _number(r.get("clamped_steps"), ".0f")]
            for r, name in named]


def summarize(root: str | Path | list, runs: list[dict] | None = None) -> str:
    """Table I, Table II and the run list of the evaluations under ``root`` (a folder or several;
    Markdown; ``runs``: :func:`load_runs`'s of it, when already loaded). Table I and II report the evaluation runs; Table II is one table per checkpoint
    and condition (latency model, disturbances), its s_best chosen on the calibration runs of
    that checkpoint and condition where there are any."""
    everything = load_runs(root) if runs is None else runs
    runs = [r for r in everything if r["split"] == "evaluation"]
    out = []
    for env in dict.fromkeys(r["env"] for r in everything):
        env_runs = [r for r in runs if r["env"] == env]
        stages, conditional = _stage_names([r for r in everything if r["env"] == env])
        title = f" ({env})" if env else ""
        out += [f"### Table I{title}: success rate per method (%)", ""]
        out += markdown_table(["method", *stages, "total (SR_e2e)", *(f"SR({c})" for c in conditional)], [
            [f"{r['policy']} + {_execution(r)}", *(_cell(r["rates"][k]) for k in [*stages, "e2e", *conditional])]
            for r in env_runs
        ]) + [""]
        for checkpoint in dict.fromkeys(r["checkpoint"] for r in env_runs):
            for condition in dict.fromkeys(_condition(r) for r in env_runs if r["checkpoint"] == checkpoint):
                ck = [r for r in env_runs if r["checkpoint"] == checkpoint and _condition(r) == condition]
                calibration = _calibration_for(everything, ck[0])
                where = f", {condition}" if condition else ""
                out += [f"### Table II{title}: execution strategies, {ck[0]['policy']} ({checkpoint}){where} (%)", ""]
                out += markdown_table(["method", *stages, "total (SR_e2e)", "p (SR_e2e vs s_best)", "chunks per episode",
                               "duration (s)", "jerk at switches (m/s^3)", "clamped steps"],
                              _table_two(ck, calibration, stages)) + [""]
        out += [f"### All runs{title}", ""]
        out += markdown_table(["checkpoint", "strategy", "split", "runs", "episodes", "SR_e2e", "mean exec len", "chunks truncated",
                       "steps per episode", "chunks per episode", "jerk at switches / elsewhere (m/s^3)"], [
            [r["checkpoint"], _label(r, r["strategy"]), r["split"], str(r["runs"]), str(r["episodes"]), _cell(r["rates"]["e2e"]),
             ", ".join(f"{s} {v:.1f}" for s, v in r["mean_exec_len"].items()),
             ", ".join(f"{s} {100 * v:.0f}%" for s, v in r["truncated_fraction"].items()),
             "-" if r.get("mean_steps") is None else f"{r['mean_steps']:.0f}",
             "-" if r.get("replans_per_episode") is None else f"{r['replans_per_episode']:.1f}",
             f"{_number(r.get('jerk_at_switch'), '.0f')} / {_number(r.get('jerk_elsewhere'), '.0f')}"]
            for r in everything if r["env"] == env
        ]) + [""]
    rows = comparisons(everything)
    if rows:
        out += _comparison_table(rows)
    together = pooled(rows)
    if together:
        out += _pooled_table(together) + _pooled_stage_table(together)
    return "\n".join(out)


def save_png(fig, path: str | Path) -> Path:
    """Lay out ``fig``, write it to ``path`` (PNG, atomically) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def error_bar(rate: dict) -> list[list[float]]:
    """matplotlib's ``yerr`` [%] of one rate's Wilson 95% interval."""
    return [[100 * max(0.0, rate["value"] - rate["ci95"][0])], [100 * max(0.0, rate["ci95"][1] - rate["value"])]]


def strategy_label(run: dict) -> str:
    """A run's execution without its condition or parameters (a legend entry of the plots whose
    panels are conditions): ``fixed s=<s>``, ``TDHD`` or the strategy's class name, ``+ RTC``
    with real-time chunking."""
    s = _fixed_s(run)
    if s is None:
        return short_label(run)
    return f"fixed s={s} + RTC" if run.get("rtc") else f"fixed s={s}"


def short_label(run: dict) -> str:
    """A strategy's class name (``TDHD`` for TDHD), ``+ RTC`` with real-time chunking: a legend entry."""
    name = "TDHD" if _is_tdhd(run) else str(run["strategy"]).split("(")[0]
    return f"{name} + RTC" if run.get("rtc") else name


def plot_sweep(root: str | Path, path: str | Path) -> Path:
    """Per-stage success (hierarchical) and SR_e2e against the fixed horizon s, with TDHD as a
    dashed line at its mean executed length, one panel per (env, checkpoint); Wilson 95% bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = load_runs(root)
    panels = list(dict.fromkeys((r["env"], r["checkpoint"]) for r in runs))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 3.8), squeeze=False)
    for ax, (env, checkpoint) in zip(axes[0], panels):
        ck = [r for r in runs if (r["env"], r["checkpoint"]) == (env, checkpoint)]
        stages, _ = _stage_names(ck)
        fixed = sorted((r for r in ck if _fixed_s(r) is not None), key=_fixed_s)
        for i, name in enumerate([*stages, "e2e"]):
            color = f"C{i}"
            if fixed:
                xs = [_fixed_s(r) for r in fixed]
                ys = [100 * r["rates"][name]["value"] for r in fixed]
                err = [[100 * max(0.0, r["rates"][name]["value"] - r["rates"][name]["ci95"][0]) for r in fixed],
                       [100 * max(0.0, r["rates"][name]["ci95"][1] - r["rates"][name]["value"]) for r in fixed]]
                ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, color=color, label=f"{name} (fixed s)")
            for r in ck:
                if _is_tdhd(r):
                    lens = [v for v in r["mean_exec_len"].values()]
                    x = sum(lens) / len(lens) if lens else 0
                    rate = r["rates"][name]
                    ax.errorbar([x], [100 * rate["value"]], yerr=error_bar(rate), marker="*", ms=12, capsize=3, color=color,
                                ls="none", label=f"{name} (TDHD, at its mean exec len)")
        ax.set(title=f"{env} - {Path(checkpoint).name}", xlabel="executed length per chunk (steps)",
               ylabel="success (%)", ylim=(-3, 103))
        ax.legend(fontsize=7)
    return save_png(fig, path)


def plot_pareto(root: str | Path | list, path: str | Path, runs: list[dict] | None = None) -> Path:
    """SR_e2e against policy calls per episode (chunks per episode, the cost of replanning), one
    panel per (env, checkpoint, condition), evaluation runs only: the fixed horizons as a line (labelled with s), TDHD and the other
    strategies as points; Wilson 95% bars. Does an adaptive horizon reach the short horizons'
    success at the long horizons' cost?"""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in (load_runs(root) if runs is None else runs)
            if r.get("replans_per_episode") is not None and r["split"] == "evaluation"]
    if not runs:
        raise ValueError(f"{root}: no evaluation run records chunks per episode (replans_per_episode): re-run tdhd_rl.evaluate.")
    panels = list(dict.fromkeys((r["env"], r["checkpoint"], _condition(r)) for r in runs))
    cols = min(2, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 3.8 * rows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)

    for ax, (env, checkpoint, condition) in zip(axes.flat, panels):
        ck = [r for r in runs if (r["env"], r["checkpoint"], _condition(r)) == (env, checkpoint, condition)]
        fixed = sorted((r for r in ck if _fixed_s(r) is not None and not r.get("rtc")), key=_fixed_s)
        if fixed:
            xs, ys = [r["replans_per_episode"] for r in fixed], [100 * r["rates"]["e2e"]["value"] for r in fixed]
            ax.plot(xs, ys, "-", color="C0", alpha=0.5)
            for r, x, y in zip(fixed, xs, ys):
                ax.errorbar([x], [y], yerr=error_bar(r["rates"]["e2e"]), marker="o", capsize=3, color="C0", ls="none")
                ax.annotate(f"s={_fixed_s(r)}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        for i, r in enumerate(r for r in ck if r not in fixed):
            marker, color = ("*", "C3") if _is_tdhd(r) else ("D", f"C{(i % 7) + 1}")
            ax.errorbar([r["replans_per_episode"]], [100 * r["rates"]["e2e"]["value"]], yerr=error_bar(r["rates"]["e2e"]),
                        marker=marker, ms=11 if marker == "*" else 6, capsize=3, color=color, ls="none",
                        label=short_label(r))
        ax.set(title=f"{env} - {Path(checkpoint).name}" + (f"\n{condition}" if condition else ""),
               xlabel="policy calls per episode (chunks, log scale)",
               ylabel="SR_e2e (%)", ylim=(-3, 103), xscale="log")
        ticks, limits = _log_axis(*ax.get_xlim())
        ax.set_xlim(*limits)
        ax.xaxis.set_major_locator(matplotlib.ticker.FixedLocator(ticks))
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.plot([], [], "o-", color="C0", label="fixed s")
        ax.legend(fontsize=7)
    return save_png(fig, path)


def _log_axis(lo: float, hi: float) -> tuple[list[float], tuple[float, float]]:
    """Ticks and limits for a log axis over ``[lo, hi]``: the 1-2-5 steps of each decade, or
    every integer multiple of the decade where fewer than two of those fall inside (a narrow
    panel), and where even those do not, the limits widened to the multiples around it."""
    decades = range(math.floor(math.log10(max(lo, 1e-9))), math.ceil(math.log10(max(hi, 1e-9))) + 1)
    for steps in ((1, 2, 5), range(1, 10)):
        candidates = sorted(m * 10.0 ** d for d in decades for m in steps)
        inside = [c for c in candidates if lo <= c <= hi]
        if len(inside) >= 2:
            return inside, (lo, hi)
    below, above = max(c for c in candidates if c <= lo), min(c for c in candidates if c >= hi)
    return [c for c in candidates if below <= c <= above], (below, above)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path, nargs="+", help="folders of evaluation runs (several machines' are merged)")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--plot", type=Path, default=None, help="PNG: success against the fixed horizon, with TDHD")
    parser.add_argument("--pareto", type=Path, default=None, help="PNG: SR_e2e against policy calls per episode")
    args = parser.parse_args(argv)
    table = summarize(args.root)
    if args.plot is not None:
        plot_sweep(args.root, args.plot)
    if args.pareto is not None:
        plot_pareto(args.root, args.pareto)
    print(table)
    if args.out is not None:
        write_text_atomic(args.out, table)


if __name__ == "__main__":
    main()
