"""The study: execution costs (jerk at chunk switches, safety clamps, contact events), resumable
cells, conditions and calibration-seed s_best in the tables, the study's configs and plots, and
the cluster launchers."""
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tdhd_rl.metrics import Rate, switch_jerk
from tests.test_evaluate import _metrics, eval_cfg, tiny_checkpoint  # noqa: F401  (the fixture)

CONF = Path(__file__).resolve().parents[1] / "conf"


# -- the cost metrics ---------------------------------------------------------------------------
def test_switch_jerk_splits_windows_at_switches():
    # one point moving at constant velocity (no jerk), then a 1 mm step at t = 6
    x = np.zeros((12, 1, 3))
    x[:, 0, 0] = 0.001 * np.arange(12)
    x[6:, 0, 0] += 0.001
    at, elsewhere = switch_jerk(x, [(5, 6)], hz=30.0)
    # the windows t .. t+3 that overlap steps 5..6 are t = 2 .. 6; the step h shows in t = 3, 4, 5
    # as h, -2h, h (the third difference of a step), times hz^3
    assert len(at) == 5 and len(elsewhere) == 4
    np.testing.assert_allclose(at, [0.0, 27.0, 54.0, 27.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(elsewhere, 0.0, atol=1e-9)
    # the largest over points; too short an episode; bad input named
    two = np.concatenate([x, 2 * x], axis=1)
    assert switch_jerk(two, [(5, 6)], 30.0)[0].max() == pytest.approx(2 * at.max())
    assert all(a.size == 0 for a in switch_jerk(x[:3], [], 30.0))
    with pytest.raises(ValueError, match=r"positions must be \[T, points, 3\]"):
        switch_jerk(x[:, 0], [], 30.0)
    with pytest.raises(ValueError, match="hz must be > 0"):
        switch_jerk(x, [], 0.0)
    with pytest.raises(ValueError, match=r"first <= last, got \(6, 5\)"):
        switch_jerk(x, [(6, 5)], 30.0)


def test_evaluate_records_costs_events_and_the_cell(tiny_checkpoint, tmp_path):  # noqa: F811
    from tdhd_rl.evaluate import evaluate

    out = tmp_path / "run"
    metrics = evaluate(eval_cfg(tiny_checkpoint, out, "fixed", episodes=2, hold_steps=2, **{"strategy.s": 5, "video.episodes": 0}))
    assert metrics["split"] == "evaluation" and metrics["seed"] == 1000 and metrics["cell"]["hold_steps"] == 2
    assert metrics["mean_duration_s"] == pytest.approx(metrics["mean_steps"] / 30.0)
    assert set(metrics["jerk"]) == {"at_switch", "elsewhere"} and metrics["jerk"]["at_switch"] >= 0
    assert set(metrics["clamped_steps_per_episode"]) == {"workspace", "velocity", "jaw"}
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert {"reach_step", "clamped_steps"} <= set(rows[0])
    for row in rows:  # an episode's reach event is a step of it exactly when it reached
        assert (row["reach_step"] != "") == (row["reach"] == "True")
        if row["reach_step"]:
            assert 0 <= int(row["reach_step"]) < int(row["steps"])
        clamped = int(row["clamped_steps"])
        assert 0 <= clamped <= 3 * int(row["steps"])


def test_a_finished_cell_is_kept_and_another_cell_is_refused(tiny_checkpoint, tmp_path, monkeypatch):  # noqa: F811
    import tdhd_rl.evaluate as ev

    cfg = eval_cfg(tiny_checkpoint, tmp_path, "fixed", episodes=2, **{"strategy.s": 5, "video.episodes": 0})
    first = ev.evaluate(cfg)

    def no_rollouts(*args, **kwargs):
        raise AssertionError("a finished cell was re-run")

    monkeypatch.setattr(ev, "make_collector", no_rollouts)
    assert ev.evaluate(cfg) == json.loads((tmp_path / "metrics.json").read_text()) == json.loads(json.dumps(first))
    with pytest.raises(ValueError, match=r"finished run of another cell \(it differs in \['strategy'\]\).*resume=false"):
        ev.evaluate({**cfg, "strategy": {**cfg["strategy"], "s": 6}})
    with pytest.raises(AssertionError, match="re-run"):
        ev.evaluate({**cfg, "resume": False})
    with pytest.raises(ValueError, match="split must be one of"):
        ev.evaluate({**cfg, "split": "test"})


def test_disturbances_are_named_by_choice_and_overrides():
    from tdhd_rl.evaluate import disturbances_name

    assert disturbances_name(None, ["strategy=fixed"]) == "none"
    assert disturbances_name("eval", []) == "eval"
    assert disturbances_name("none", ["env.disturbances.needle_slip=0.04"]) == "none + env.disturbances.needle_slip=0.04"
    assert disturbances_name(None, ["+env.disturbances.latency=2"]) == "env.disturbances.latency=2"


# -- tables ---------------------------------------------------------------------------------------
def _cell(root, s, successes, trials, *, split="evaluation", disturbances="eval", tdhd=False):
    config = ({"_target_": "tdhd_rl.transforms.TDHDTransform", "s_max": 25, "s_min": 5} if tdhd else
              {"_target_": "tdhd_rl.transforms.FixedHorizon", "s": s})
    strategy = "TDHDTransform(...)" if tdhd else f"FixedHorizon(s={s})"
    _metrics(root, strategy, (trials, successes), trials, config=config, replans=100.0 / (s or 10))
    m = json.loads((root / "metrics.json").read_text())
    m.update(split=split, disturbances_name=disturbances, hold_steps=3, latency="hold",
             jerk={"at_switch": 100.0, "elsewhere": 10.0}, clamped_steps_per_episode={"velocity": 4.0, "jaw": 1.0},
             mean_duration_s=9.5)
    (root / "metrics.json").write_text(json.dumps(m))


def test_summarize_picks_s_best_on_the_calibration_seeds_per_condition(tmp_path):
    from tdhd_rl.summarize import load_runs, summarize

    a, b = tmp_path / "machine_a", tmp_path / "machine_b"  # two machines' output folders, merged
    _cell(a / "e5", 5, 60, 100)
    _cell(a / "e25", 25, 70, 100)
    _cell(b / "tdhd", None, 75, 100, tdhd=True)
    _cell(b / "c5", 5, 80, 100, split="calibration")  # s = 5 is best on the calibration seeds
    _cell(b / "c25", 25, 50, 100, split="calibration")
    _cell(a / "none25", 25, 90, 100, disturbances="none")  # another condition: its own Table II
    runs = load_runs([a, b])
    assert {r["split"] for r in runs} == {"evaluation", "calibration"} and len(runs) == 6
    table = summarize([a, b])
    assert "### Table II (needle): execution strategies, pi0 (runs/a/policy.pt), hold d=3, disturbances eval (%)" in table
    assert "### Table II (needle): execution strategies, pi0 (runs/a/policy.pt), hold d=3 (%)" in table
    assert "| Fixed s_best (s=5, chosen on the calibration seeds) | 100.0 [96-100] (n=100) | 60.0 [50-69] (n=100) |" in table
    assert "| Fixed s_best on these trials (s=25, the paper's choice) |" in table
    # TDHD's p against the calibrated s_best (75/100 vs 60/100), then the costs
    p = f"{__import__('tdhd_rl.metrics', fromlist=['x']).fisher_exact_p(75, 100, 60, 100):.2g}"
    assert f"| 75.0 [66-82] (n=100) | {p} | 10.0 | 9.5 | 100 | 5 |" in table
    # calibration runs are not reported in Table I
    table_one = table.split("### Table II")[0]
    assert table_one.count("fixed s=5") == 1 and Rate(80, 100).value == 0.8


def test_every_strategy_is_tested_against_its_s_best_with_holms_adjustment(tmp_path):
    """One row per strategy other than the plain fixed horizons, against the s_best of its own
    condition (chosen on the calibration seeds where there are any), Holm-adjusted over them all."""
    from tdhd_rl.metrics import fisher_exact_p, holm_adjust
    from tdhd_rl.summarize import comparisons, load_runs, summarize

    _cell(tmp_path / "e5", 5, 60, 100)
    _cell(tmp_path / "e25", 25, 70, 100)
    _cell(tmp_path / "tdhd", None, 85, 100, tdhd=True)
    _cell(tmp_path / "c5", 5, 80, 100, split="calibration")  # s_best = s = 5 (60 on the reported trials)
    _cell(tmp_path / "c25", 25, 50, 100, split="calibration")
    _cell(tmp_path / "n25", 25, 90, 100, disturbances="none")  # no calibration runs: s_best on its trials
    _cell(tmp_path / "n10", 10, 80, 100, disturbances="none")
    _cell(tmp_path / "ntdhd", None, 91, 100, disturbances="none", tdhd=True)
    rows = comparisons(load_runs([tmp_path]))
    assert [(r["s_best"]["strategy"], r["calibrated"]) for r in rows] == [("FixedHorizon(s=25)", False),
                                                                        ("FixedHorizon(s=5)", True)]
    raw = [fisher_exact_p(91, 100, 90, 100), fisher_exact_p(85, 100, 60, 100)]
    assert [r["p"] for r in rows] == pytest.approx(raw)
    assert [r["p_holm"] for r in rows] == pytest.approx(holm_adjust(raw)) and rows[1]["p_holm"] == pytest.approx(2 * raw[1])
    table = summarize([tmp_path])
    assert "Holm's adjustment over these 2 comparisons" in table and "| s=25 (best of 2 on these trials) |" in table
    assert [r["among"] for r in rows] == [[10, 25], [5, 25]]
    assert f"| s=5 (calibration seeds, of s = 5, 25) | 60.0 [50-69] (n=100) | {raw[1]:.2g} | {2 * raw[1]:.2g} |" in table


def test_each_strategy_is_pooled_over_its_conditions_against_their_s_best(tmp_path):
    """Mantel-Haenszel over the conditions whose s_best was chosen among several fixed horizons; a
    strategy's variants (other parameters) are pooled apart and named by what differs."""
    from tdhd_rl.metrics import mantel_haenszel
    from tdhd_rl.summarize import comparisons, load_runs, pooled, summarize

    _cell(tmp_path / "e5", 5, 60, 100)  # eval disturbances: s_best s = 5 on the calibration seeds
    _cell(tmp_path / "e25", 25, 70, 100)
    _cell(tmp_path / "c5", 5, 80, 100, split="calibration")
    _cell(tmp_path / "c25", 25, 50, 100, split="calibration")
    _cell(tmp_path / "etdhd", None, 66, 100, tdhd=True)
    _cell(tmp_path / "n25", 25, 90, 100, disturbances="none")  # none: s_best s = 25, the better of two on the trials
    _cell(tmp_path / "n10", 10, 80, 100, disturbances="none")
    _cell(tmp_path / "ntdhd", None, 93, 100, disturbances="none", tdhd=True)
    for name, disturbances in (("esmax", "eval"), ("nsmax", "none")):  # TDHD capped at s_max = 15 in both
        _cell(tmp_path / name, None, 50, 100, disturbances=disturbances, tdhd=True)
        m = json.loads((tmp_path / name / "metrics.json").read_text())
        m.update(strategy="TDHDTransform(s_min=5, s_max=15)", strategy_config={**m["strategy_config"], "s_max": 15})
        (tmp_path / name / "metrics.json").write_text(json.dumps(m))
    for name in ("etdhd", "ntdhd"):
        m = json.loads((tmp_path / name / "metrics.json").read_text())
        m.update(strategy="TDHDTransform(s_min=5, s_max=25)")
        (tmp_path / name / "metrics.json").write_text(json.dumps(m))
    _cell(tmp_path / "x25", 25, 40, 100, disturbances="slip")  # a condition with one fixed horizon: left out
    _cell(tmp_path / "xtdhd", None, 90, 100, disturbances="slip", tdhd=True)
    runs = load_runs([tmp_path])
    rows = sorted(pooled(comparisons(runs)), key=lambda r: r["strategy"], reverse=True)
    assert [(r["strategy"], len(r["rows"]), r["calibrated"]) for r in rows] == [("TDHD (s_max=25)", 2, 1),
                                                                              ("TDHD (s_max=15)", 2, 1)]
    expected = mantel_haenszel([(66, 100, 60, 100), (93, 100, 90, 100)])
    assert rows[0]["risk_difference"] == pytest.approx(expected["risk_difference"])
    assert rows[0]["p"] == pytest.approx(expected["p"]) and rows[0]["trials"] == (200, 200)
    assert rows[0]["successes"] == (66 + 93, 60 + 90)
    table = summarize([tmp_path])
    assert "pooled over its conditions: Mantel-Haenszel, and Holm's adjustment over these 2 strategies" in table
    assert f"| TDHD (s_max=25) | 2 (1) | 79.5 (n=200) | 75.0 (n=200) | {100 * expected['risk_difference']:+.1f} [" in table
    from tdhd_rl.study import plot_forest

    assert plot_forest(runs, tmp_path / "forest.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="no strategy has two or more conditions"):
        plot_forest([r for r in runs if r["disturbances"]], tmp_path / "none.png")  # "": the condition without


def test_every_pareto_panel_labels_its_policy_call_axis(tmp_path, monkeypatch):
    """A panel whose points span less than one of the 1-2-5 steps (21-40 policy calls) still has
    labelled ticks on its log axis."""
    from tdhd_rl import summarize

    for name, s, replans in (("a", 15, 34.4), ("b", 20, 26.2)):
        _cell(tmp_path / name, s, 30, 100)
        m = json.loads((tmp_path / name / "metrics.json").read_text())
        m["replans_per_episode"] = replans
        (tmp_path / name / "metrics.json").write_text(json.dumps(m))
    _cell(tmp_path / "wide5", 5, 30, 100, disturbances="none")  # 20 policy calls ...
    _cell(tmp_path / "wide25", 25, 30, 100, disturbances="none")  # ... and 4
    figures = []
    monkeypatch.setattr(summarize, "save_png", lambda fig, path: figures.append(fig) or path)
    summarize.plot_pareto([tmp_path], tmp_path / "pareto.png")
    figures[0].canvas.draw()  # the tick labels are set at draw time
    for ax in (a for a in figures[0].axes if a.get_visible()):
        lo, hi = ax.get_xlim()
        ticks = [t for t in ax.xaxis.get_majorticklocs() if lo <= t <= hi]
        assert len(ticks) >= 2, (ax.get_title(), (lo, hi), ticks)
        assert all(label.get_text() for label in ax.get_xticklabels() if lo <= label.get_position()[0] <= hi)


def test_the_delay_plot_keeps_runs_with_the_closures_held(tmp_path):
    """Cells run with ``jaw_hold`` (their delay label reads "hold d=3, jaw hold 6") are plotted
    against their latency model, in a panel of their own, not dropped from an empty figure."""
    from tdhd_rl.study import delay_panels
    from tdhd_rl.summarize import load_runs

    for name, latency, hold, jaw in [("d0", "hold", 0, 6), ("h3", "hold", 3, 6), ("c3", "concurrent", 3, 6),
                                     ("plain", "hold", 3, 0)]:
        _cell(tmp_path / name, 25, 90, 100)
        m = json.loads((tmp_path / name / "metrics.json").read_text())
        m.update(latency=latency, hold_steps=hold, jaw_hold=jaw)
        (tmp_path / name / "metrics.json").write_text(json.dumps(m))
    panels = delay_panels(load_runs([tmp_path]))
    assert set(panels) == {"needle, disturbances eval, jaw hold 6", "needle, disturbances eval"}
    held = panels["needle, disturbances eval, jaw hold 6"]
    assert held["delays"] == ["hold d=0", "hold d=3", "concurrent d=3"]
    assert sorted(held["lines"]["fixed s=25"]) == [0, 1, 2]
    assert panels["needle, disturbances eval"]["delays"] == ["hold d=3"]


def test_the_delay_plot_keeps_latency_models_outside_the_study_grid(tmp_path):
    """A run under a latency model the study does not sweep (concurrent d = 1) is placed after
    the study's own, not dropped."""
    from tdhd_rl.study import delay_panels
    from tdhd_rl.summarize import load_runs

    for name, latency, hold in [("c1", "concurrent", 1), ("h3", "hold", 3)]:
        _cell(tmp_path / name, 25, 90, 100)
        m = json.loads((tmp_path / name / "metrics.json").read_text())
        m.update(latency=latency, hold_steps=hold)
        (tmp_path / name / "metrics.json").write_text(json.dumps(m))
    panel = delay_panels(load_runs([tmp_path]))["needle, disturbances eval"]
    assert panel["delays"] == ["hold d=3", "concurrent d=1"]
    assert sorted(panel["lines"]["fixed s=25"]) == [0, 1]


def test_a_plot_legend_names_the_strategy_not_its_parameters():
    from tdhd_rl.summarize import strategy_label

    gate = {"strategy": "AgreementGate(theta_abs=0.0379459, r_thresh=1.77683, s_min=5, s_max=25, num_samples=3)",
            "strategy_config": {"_target_": "tdhd_rl.transforms.AgreementGate"}, "latency": "hold", "disturbances": "eval"}
    assert strategy_label(gate) == "AgreementGate"
    assert strategy_label({**gate, "rtc": True}) == "AgreementGate + RTC"
    fixed = {"strategy": "FixedHorizon(s=10, num_samples=1)", "strategy_config": {"_target_": "tdhd_rl.transforms.FixedHorizon", "s": 10}}
    assert strategy_label(fixed) == "fixed s=10" and strategy_label({**fixed, "rtc": True}) == "fixed s=10 + RTC"
    tdhd = {"strategy": "TDHDTransform(theta_abs=0.04)", "strategy_config": {"_target_": "tdhd_rl.transforms.TDHDTransform"}}
    assert strategy_label(tdhd) == "TDHD"


# -- configs ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("suite", ["needle", "tissue"])
def test_study_configs_compose(suite):
    from hydra import compose, initialize_config_dir

    import tdhd_rl.evaluate  # noqa: F401  (registers the strategy schemas)

    experiments = sorted(p.stem for p in (CONF / "experiment").glob(f"study_{suite}*.yaml"))
    assert f"study_{suite}" in experiments and f"study_{suite}_calibration" in experiments
    seeds = {"evaluation": [], "calibration": []}
    for name in experiments:
        with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
            cfg = compose(config_name="evaluate", overrides=[f"+experiment={name}"], return_hydra_config=True)
        assert cfg.env.name == suite and Path(cfg.checkpoint).exists(), name
        params = cfg.hydra.sweeper.params
        for option in str(params.strategy).split(","):
            assert (CONF / "strategy" / f"{option}.yaml").exists(), (name, option)
        for option in str(params["+delay"]).split(","):
            assert (CONF / "delay" / f"{option}.yaml").exists(), (name, option)
        for option in str(params["+disturbances"]).split(","):
            assert (CONF / "disturbances" / f"{option}.yaml").exists(), (name, option)
        assert cfg.split == ("calibration" if name.endswith("_calibration") else "evaluation")
        # the evaluation seeds are 1000 onwards, a repeat's its own range (another evaluation split)
        assert (cfg.seed != 1000) if cfg.split == "calibration" or name.endswith("_repeat") else cfg.seed == 1000, name
        assert cfg.episodes >= (100 if name in (f"study_{suite}", f"study_{suite}_calibration") else 50)
        # each env is seeded once (seed + i); the range up to seed + episodes stays clear of it either way
        seeds[cfg.split].append((name, range(cfg.seed, cfg.seed + cfg.episodes + cfg.num_envs)))
    # no trial of an evaluation split is one s_best or a threshold was chosen on
    for name, reported in seeds["evaluation"]:
        for other, chosen in seeds["calibration"]:
            assert not set(reported) & set(chosen), (name, other)


# -- plots --------------------------------------------------------------------------------------------
def test_study_report_writes_tables_and_plots(tiny_checkpoint, tmp_path):  # noqa: F811
    from tdhd_rl.evaluate import evaluate
    from tdhd_rl.study import event_profile, main

    root = tmp_path / "runs"
    for name, strategy, extra in (("f5", "fixed", {"strategy.s": 5}), ("tdhd", "tdhd", {"strategy.s_max": 10}),
                                  ("f5_d0", "fixed", {"strategy.s": 5, "hold_steps": 0})):
        evaluate(eval_cfg(tiny_checkpoint, root / name, strategy, episodes=2, **{"video.episodes": 0}, **extra))
    profile = event_profile(root / "tdhd")
    assert set(profile) == {"reach"} and sum(profile["reach"]["chunks"]) >= 0
    main([str(root), "--out-dir", str(tmp_path / "study")])
    for name in ("tables.md", "pareto.png", "delay.png", "events.png"):
        assert (tmp_path / "study" / name).stat().st_size > 1000, name
    main([str(root), "--out-dir", str(tmp_path / "study"), "--level", "needle_slip"])  # every run's is 0.0
    assert (tmp_path / "study" / "level.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="boundary_drift"):  # a tissue disturbance: no needle run has it
        main([str(root), "--out-dir", str(tmp_path / "study"), "--level", "boundary_drift"])


# -- launchers ------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("launcher", [
    ["hydra/launcher=submitit_local", "hydra.launcher.timeout_min=20"],
    ["hydra/launcher=ray", "+hydra.launcher.ray.init.num_cpus=2", "+hydra.launcher.ray.init.include_dashboard=false",
     "+hydra.launcher.ray.init._node_ip_address=127.0.0.1"],  # a local instance on loopback
], ids=["submitit_local", "ray"])
def test_a_sweep_runs_on_a_cluster_launcher_and_resumes(tiny_checkpoint, tmp_path, launcher):  # noqa: F811
    import os

    sweep = tmp_path / "sweep"
    args = [sys.executable, "-m", "tdhd_rl.evaluate", "--multirun", *launcher, "strategy=fixed_s5,fixed_s10",
            f"checkpoint={tiny_checkpoint}", "env=needle_reach", "env.image_size=[16,16]", "env.max_steps=30",
            "episodes=2", "chunks_per_batch=2", "threads=1", "video.episodes=0", f"hydra.sweep.dir={sweep}",
            "hydra.sweep.subdir=${hydra:job.override_dirname}"]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    subprocess.run(args, check=True, cwd=tmp_path, capture_output=True, env=env, timeout=900)
    cells = sorted(sweep.rglob("metrics.json"))  # one folder per cell, named by its overrides
    assert len(cells) == 2
    kept, killed = cells
    stamp = kept.stat().st_mtime_ns
    killed.unlink()  # as if the sweep was killed before this cell finished
    subprocess.run(args, check=True, cwd=tmp_path, capture_output=True, env=env, timeout=900)
    assert killed.exists() and kept.stat().st_mtime_ns == stamp  # the finished cell was kept


def test_a_markdown_table_escapes_the_pipes_in_its_cells():
    """The conditional rates' names (``lift|reach``) in a header or a cell split the row into more
    columns than the delimiter row has, and the table does not render."""
    import re

    from tdhd_rl.summarize import markdown_table as _table

    lines = _table(["method", "SR(lift|reach)"], [["a|b", "1"]])
    cells = [len(re.split(r"(?<!\\)\|", line)) for line in lines]
    assert len(set(cells)) == 1, lines
    assert lines[0] == "| method | SR(lift\\|reach) |" and lines[2] == "| a\\|b | 1 |"
