"""Evaluation: the paper's hierarchical rates with Wilson intervals, and the evaluate app."""
import json

import numpy as np
import pytest

from tdhd_rl.metrics import fisher_exact_p, hierarchical_rates, holm_adjust, wilson_interval
from tests.test_policy import TOKENIZER

STAGES = ("reach", "pick", "regrasp")


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(10, 20)
    assert lo == pytest.approx(0.2993, abs=1e-4) and hi == pytest.approx(0.7007, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="11 of 10"):
        wilson_interval(11, 10)


def test_fisher_exact_p_known_values():
    # the tea-tasting table [[3, 1], [1, 3]]: (16 + 16 + 1 + 1) / 70; scipy's example [[6, 2], [1, 4]]: 176 / 1716
    assert fisher_exact_p(3, 4, 1, 4) == pytest.approx(34 / 70)
    assert fisher_exact_p(6, 8, 1, 5) == pytest.approx(176 / 1716)
    assert fisher_exact_p(1, 5, 6, 8) == pytest.approx(176 / 1716)  # symmetric in the runs
    assert fisher_exact_p(50, 100, 50, 100) == pytest.approx(1.0)
    assert fisher_exact_p(96, 100, 75, 100) < 1e-4 < fisher_exact_p(53, 100, 61, 100)
    assert fisher_exact_p(0, 0, 0, 0) == 1.0
    with pytest.raises(ValueError, match="run b: need 0 <= successes <= trials, got 5 of 4"):
        fisher_exact_p(1, 2, 5, 4)


def test_holm_adjust_known_values():
    # m = 4: sorted 0.005, 0.01, 0.03, 0.04 -> 4 x 0.005, 3 x 0.01, 2 x 0.03, max(0.06, 1 x 0.04), in the input's order
    assert holm_adjust([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm_adjust([0.2, 0.5]) == pytest.approx([0.4, 0.5]) and holm_adjust([0.9, 0.8]) == [1.0, 1.0]
    assert holm_adjust([0.02]) == [0.02] and holm_adjust([]) == []
    with pytest.raises(ValueError, match="p-value 1 must be in \\[0, 1\\], got nan"):
        holm_adjust([0.1, float("nan")])


def test_mantel_haenszel_known_values():
    import math

    from tdhd_rl.metrics import mantel_haenszel

    # statsmodels' StratifiedTable(...).test_null_odds(correction=False) on these three strata:
    # statistic 2.3343953656770458, p 0.12654411680096356
    pooled = mantel_haenszel([(38, 100, 32, 100), (33, 100, 29, 100), (51, 100, 43, 100)])
    assert pooled["p"] == pytest.approx(0.12654411680096356, rel=1e-9) and pooled["strata"] == 3
    assert pooled["risk_difference"] == pytest.approx(0.06)  # equal weights: the mean of 6, 4 and 8 points
    # one stratum: the plain difference, its Wald interval, Pearson's chi-square x (N - 1) / N
    one = mantel_haenszel([(38, 100, 32, 100)])
    half = 1.959963984540054 * math.sqrt(0.38 * 0.62 / 100 + 0.32 * 0.68 / 100)
    assert one["ci95"] == pytest.approx((0.06 - half, 0.06 + half))
    pearson = 200 * (38 * 68 - 62 * 32) ** 2 / (100 * 100 * 70 * 130)
    assert one["p"] == pytest.approx(math.erfc(math.sqrt(pearson * 199 / 200 / 2)))
    assert mantel_haenszel([(10, 10, 20, 20)])["p"] == 1.0  # every trial succeeded: nothing to test
    with pytest.raises(ValueError, match="stratum 1, run b: .* got 3 of 0"):
        mantel_haenszel([(1, 2, 1, 2), (1, 2, 3, 0)])
    with pytest.raises(ValueError, match="at least one stratum"):
        mantel_haenszel([])


def test_hierarchical_rates_follow_the_paper():
    # 20 trials: 20 reach, 18 pick, 12 regrasp -> pi0.5+TDHD needle row of Table I (100/90/60)
    success = np.zeros((20, 3), bool)
    success[:, 0] = True
    success[:18, 1] = True
    success[:12, 2] = True
    success[19, 2] = True  # regrasp without pick does not count (hierarchy)
    rates = hierarchical_rates(success, STAGES)
    assert rates["reach"].value == 1.0 and rates["pick"].value == 0.9 and rates["regrasp"].value == 0.6
    assert rates["e2e"].value == 0.6
    assert rates["pick|reach"].value == 0.9
    assert rates["regrasp|reach&pick"].successes == 12 and rates["regrasp|reach&pick"].trials == 18
    assert rates["regrasp|reach&pick"].value == pytest.approx(0.667, abs=1e-3)
    with pytest.raises(ValueError, match="trials, 3"):
        hierarchical_rates(np.zeros((4, 2), bool), STAGES)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory, tiny_policy_config):
    from tdhd_rl.modules import make_policy, save_policy

    policy = make_policy(tiny_policy_config(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], horizon=12), tokenizer=TOKENIZER, seed=0)
    return save_policy(policy, tmp_path_factory.mktemp("ckpt") / "policy.pt")


def eval_cfg(checkpoint, out_dir, strategy, **overrides):
    from pathlib import Path

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=[
            f"checkpoint={checkpoint}", f"strategy={strategy}", "env=needle_reach", "env.image_size=[16,16]",
            "env.max_steps=30", "episodes=3", "num_envs=2", "chunks_per_batch=2", "threads=1",
            f"out_dir={out_dir}", *[f"{k}={v}" for k, v in overrides.items()]])
    return OmegaConf.to_container(cfg, resolve=False)


S5 = {"strategy.s": 5}  #: with strategy "fixed": the fixed horizon s = 5


@pytest.mark.parametrize("strategy", ["tdhd", "fixed"])
def test_evaluate_app_writes_the_tables(tiny_checkpoint, tmp_path, strategy):
    from tdhd_rl.evaluate import evaluate

    cfg = eval_cfg(tiny_checkpoint, tmp_path, strategy, **{"strategy.s_max": 10} if strategy == "tdhd" else S5)
    metrics = evaluate(cfg)
    assert metrics["episodes"] == 3
    assert set(metrics["rates"]) == {"reach", "e2e"}
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["rates"]["reach"]["trials"] == 3
    import csv

    rows = list(csv.DictReader((tmp_path / "chunks.csv").open()))
    lens = [int(r["exec_len"]) for r in rows]
    assert lens and all(1 <= n <= (10 if strategy == "tdhd" else 5) for n in lens)
    first = [r for r in rows if r["episode"] == "0"]
    # each chunk starts where the previous one's executed steps ended
    assert [int(r["start_step"]) for r in first] == [sum(int(p["steps"]) for p in first[:i]) for i in range(len(first))]
    truncated = metrics["truncated_fraction"]["reach"]
    assert truncated == pytest.approx(sum(n < (10 if strategy == "tdhd" else 5) for n in lens) / len(lens))
    if strategy == "fixed":
        assert set(lens) == {5} and truncated == 0.0
    assert saved["strategy_config"]["_target_"].endswith("TDHDTransform" if strategy == "tdhd" else "FixedHorizon")
    assert "| strategy |" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "exec_len_divergence.png").stat().st_size > 1000
    assert np.load(tmp_path / "divergence.npy").shape == (len(lens), 12)


@pytest.mark.parametrize("strategy, overrides, statistic, k", [
    ("agreement", {"strategy.s_max": 10}, "spread", 3),
    ("denoising_spread", {"strategy.s_max": 10}, "denoising_spread", 1),
    ("temporal_ensemble", {}, "ensemble_shift", 1),  # ACT's default: a query every step
])
def test_evaluate_runs_every_other_strategy(tiny_checkpoint, tmp_path, strategy, overrides, statistic, k):
    import csv

    from tdhd_rl.evaluate import evaluate

    cfg = eval_cfg(tiny_checkpoint, tmp_path, strategy, episodes=2, **overrides, **{"video.episodes": 0})
    metrics = evaluate(cfg)
    assert metrics["episodes"] == 2 and metrics["statistic"] == statistic
    assert metrics["strategy"].startswith({"agreement": "AgreementGate", "denoising_spread": "DenoisingSpreadGate",
                                           "temporal_ensemble": "TemporalEnsemble"}[strategy])
    assert f"num_samples={k}" in metrics["strategy"] or k == 1
    rows = list(csv.DictReader((tmp_path / "chunks.csv").open()))
    values = np.load(tmp_path / f"{statistic}.npy")  # [chunks, H], the rows of chunks.csv
    assert rows and values.shape == (len(rows), 12) and not (tmp_path / "divergence.npy").exists()
    for row, stat in zip(rows, values):
        n = int(row["exec_len"])
        assert row["statistic"] == statistic
        assert float(row["statistic_max_executed"]) == pytest.approx(float(np.nanmax(stat[:n])))
        assert row["statistic_at_cut"] == "" if n == 12 else float(row["statistic_at_cut"]) == pytest.approx(float(stat[n]))
    lens = {int(r["exec_len"]) for r in rows}
    assert lens == {1} if strategy == "temporal_ensemble" else lens <= set(range(5, 11))
    assert (tmp_path / "exec_len_divergence.png").stat().st_size > 1000


@pytest.mark.parametrize("strategy, overrides", [("tdhd", {"strategy.s_max": 10}), ("fixed", S5)])
def test_evaluate_with_concurrent_latency_and_rtc(tiny_checkpoint, tmp_path, strategy, overrides):
    import csv

    from tdhd_rl.evaluate import evaluate
    from tdhd_rl.summarize import summarize

    for rtc in (False, True):
        out = tmp_path / f"rtc_{rtc}"
        cfg = eval_cfg(tiny_checkpoint, out, strategy, episodes=2, hold_steps=2, latency="concurrent",
                       **{"rtc.enabled": str(rtc).lower(), "video.episodes": 0}, **overrides)
        metrics = evaluate(cfg)
        assert metrics["episodes"] == 2 and metrics["latency"] == "concurrent" and metrics["rtc"]["enabled"] is rtc
        rows = list(csv.DictReader((out / "chunks.csv").open()))
        # every chunk but an episode's first runs max(exec_len, d) steps (fewer only where the episode ends)
        for prev, row in zip(rows, rows[1:]):
            if row["episode"] == prev["episode"]:
                assert int(row["steps"]) <= max(int(row["exec_len"]), 2)
    table = summarize(tmp_path)
    label = "fixed s=5" if strategy == "fixed" else "TDHD"
    assert f"{label}, concurrent d=2 + RTC" in table and f"{label}, concurrent d=2 |" in table


def test_evaluate_holds_and_reports_jaw_closures(tiny_checkpoint, tmp_path):
    import csv

    from tdhd_rl.evaluate import evaluate
    from tdhd_rl.summarize import summarize

    for hold in (0, 6):
        out = tmp_path / f"hold_{hold}"
        metrics = evaluate(eval_cfg(tiny_checkpoint, out, "fixed", episodes=2, jaw_hold=hold, **S5, **{"video.episodes": 0}))
        assert metrics["jaw_hold"] == hold
        if not hold:
            assert metrics["jaw_hold_report"] is None and "jaw_hold" not in metrics["cell"]  # the cells run before it resume
            continue
        rows = list(csv.DictReader((out / "chunks.csv").open()))
        report = metrics["jaw_hold_report"]
        assert metrics["cell"]["jaw_hold"] == 6 and report["steps"] == 6
        # every chunk the collector asked for, at least the recorded ones; their executed steps counted
        assert report["chunks"] >= len(rows) and report["executed_steps"] >= 5 * len(rows)
        assert 0 <= report["extended_commands"] <= 2 * report["executed_steps"]
    table = summarize(tmp_path)
    rows = [line for line in table.splitlines() if "FixedHorizon(s=5" in line]
    # the held and the unheld cell are rows of their own (summarize does not pool them)
    assert len(rows) >= 2 and any("jaw hold 6" in r for r in rows) and any("jaw hold" not in r for r in rows)
    with pytest.raises(ValueError, match="jaw_hold"):
        evaluate(eval_cfg(tiny_checkpoint, tmp_path / "bad", "fixed", jaw_hold=-1, **S5))


def test_invalid_strategy_fails_before_any_env(tiny_checkpoint, tmp_path):
    from tdhd_rl.evaluate import evaluate

    cfg = eval_cfg(tiny_checkpoint, tmp_path, "tdhd", **{"strategy.s_min": 30})
    with pytest.raises(Exception, match=r"s_min \(30\) must not exceed s_max \(25\)"):
        evaluate(cfg)
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        evaluate({**cfg, "checkpoint": str(tmp_path / "nowhere.pt")})


def test_summarize_merges_runs(tiny_checkpoint, tmp_path):
    from tdhd_rl.evaluate import evaluate
    from tdhd_rl.summarize import summarize

    for s in (5, 10):
        evaluate(eval_cfg(tiny_checkpoint, tmp_path / f"fixed_s{s}", "fixed", episodes=2, **{"strategy.s": s}))
    table = summarize(tmp_path)
    assert table.count("FixedHorizon(s=") == 2
    assert "| method | reach | total (SR_e2e) |" in table and "pi0 + fixed s=5 |" in table
    assert "Fixed s_max (s=10)" in table and "Fixed s_best (s=" in table
    with pytest.raises(FileNotFoundError, match="no metrics.json"):
        summarize(tmp_path / "empty")


@pytest.mark.parametrize("name, env", [("ablation", "needle"), ("table1", "needle"), ("tissue_ablation", "tissue")])
def test_experiment_configs_compose(name, env):
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=[f"+experiment={name}"], return_hydra_config=True)
    assert cfg.env.name == env and cfg.episodes == 50
    params = cfg.hydra.sweeper.params
    if name == "table1":  # Fixed s_max and TDHD
        assert str(params.strategy).split(",") == ["fixed", "tdhd_pi0_needle"]
        for option in str(params.strategy).split(","):
            assert (Path(conf) / "strategy" / f"{option}.yaml").exists(), option
    else:  # the paper's fixed-horizon sweep, one fixed config
        assert cfg.strategy._target_.endswith("FixedHorizon") and params["strategy.s"] == "5,10,15,20,25"
        assert f"strategy=tdhd_pi0_{env}" in (Path(conf) / "experiment" / f"{name}.yaml").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["basic", "joblib"])
def test_multirun_cli_and_summarize(tiny_checkpoint, tmp_path, launcher):
    import subprocess
    import sys

    args = [sys.executable, "-m", "tdhd_rl.evaluate", "--multirun", f"hydra/launcher={launcher}",
            "strategy=fixed", "strategy.s=5,10", f"checkpoint={tiny_checkpoint}", "env=needle_reach",
            "env.image_size=[16,16]", "env.max_steps=30", "episodes=2", "chunks_per_batch=2", "threads=1",
            f"hydra.sweep.dir={tmp_path / 'sweep'}"]
    subprocess.run(args, check=True, cwd=tmp_path, capture_output=True)
    out = subprocess.run([sys.executable, "-m", "tdhd_rl.summarize", str(tmp_path / "sweep")], check=True,
                         capture_output=True, text=True).stdout
    assert "FixedHorizon(s=5" in out and "FixedHorizon(s=10" in out


def test_each_env_contributes_its_quota(tiny_checkpoint, tmp_path):
    import csv

    from tdhd_rl.evaluate import evaluate

    evaluate(eval_cfg(tiny_checkpoint, tmp_path, "fixed", episodes=5, num_envs=2, **S5))
    envs = [int(r["env"]) for r in csv.DictReader((tmp_path / "episodes.csv").open())]
    assert sorted(envs) == [0, 0, 0, 1, 1]


def _metrics(root, strategy, successes, trials, name=None, checkpoint="runs/a/policy.pt", config=None, replans=None):
    from tdhd_rl.metrics import Rate

    def rate(k, n):
        r = Rate(k, n)
        return {"value": r.value, "successes": k, "trials": n, "ci95": r.interval}

    root.mkdir(parents=True, exist_ok=True)
    reach, pick = successes
    (root / "metrics.json").write_text(json.dumps({
        "strategy": strategy, "strategy_name": name, "env": "needle", "policy": "pi0", "checkpoint": checkpoint,
        **({} if config is None else {"strategy_config": config}),
        "episodes": trials, "mean_exec_len": {"reach": 10.0, "pick": None},
        **({} if replans is None else {"replans_per_episode": replans}),
        "rates": {"reach": rate(reach, trials), "pick": rate(pick, trials), "e2e": rate(pick, trials),
                  "pick|reach": rate(pick, reach)},
    }))


def test_summarize_pools_seeds_and_picks_s_best(tmp_path):
    from tdhd_rl.summarize import load_runs, summarize

    def fixed(s):
        return {"_target_": "tdhd_rl.transforms.FixedHorizon", "s": s, "num_samples": 1}

    _metrics(tmp_path / "0", "FixedHorizon(s=5, num_samples=1)", (9, 4), 10, config=fixed(5), replans=40.0)
    _metrics(tmp_path / "1", "FixedHorizon(s=5, num_samples=1)", (10, 6), 10, config=fixed(5), replans=42.0)  # a second seed: pooled
    _metrics(tmp_path / "2", "FixedHorizon(s=25, num_samples=1)", (10, 8), 10, replans=9.0)
    # a run without strategy_config in its metrics: the strategy comes from the run's Hydra config
    (tmp_path / "2" / ".hydra").mkdir()
    (tmp_path / "2" / ".hydra" / "config.yaml").write_text(
        "strategy:\n  _target_: tdhd_rl.transforms.FixedHorizon\n  s: 25\n  num_samples: 1\nepisodes: 10\n")
    _metrics(tmp_path / "3", "TDHDTransform(theta_abs=0.1, r_thresh=2.0, s_min=5, s_max=25, xi=1e-06, num_samples=2)",
             (10, 9), 10, name="tdhd_pi0_needle", replans=15.0,
             config={"_target_": "tdhd_rl.transforms.TDHDTransform", "theta_abs": 0.1, "r_thresh": 2.0, "s_min": 5,
                     "s_max": 25, "xi": 1e-6, "num_samples": 2})
    runs = load_runs(tmp_path)
    pooled = next(r for r in runs if r["strategy"].startswith("FixedHorizon(s=5"))
    assert pooled["runs"] == 2 and pooled["rates"]["pick"]["successes"] == 10 and pooled["rates"]["pick"]["trials"] == 20
    assert pooled["rates"]["pick|reach"]["trials"] == 19
    table = summarize(tmp_path)
    assert "| pi0 + fixed s=5 | 95.0 [76-99] (n=20) | 50.0 [30-70] (n=20) |" in table
    assert "| Fixed s_max (s=25) |" in table and "| Fixed s_best (s=25) |" in table  # 8/10 beats 10/20
    # Table II: SR_e2e and Fisher's exact p against s_best (TDHD 9/10 against s = 25's 8/10)
    p = f"{fisher_exact_p(9, 10, 8, 10):.2g}"
    assert "| TDHD (tdhd_pi0_needle) | 100.0 [72-100] (n=10) | 90.0 [60-98] (n=10) | 90.0 [60-98] (n=10) | " + p + " |" in table
    assert "| Fixed s_best (s=25) | 100.0 [72-100] (n=10) | 80.0 [49-94] (n=10) | 80.0 [49-94] (n=10) | - |" in table
    from tdhd_rl.summarize import main

    main([str(tmp_path), "--out", str(tmp_path / "t" / "tables.md"), "--plot", str(tmp_path / "t" / "sweep.png"),
          "--pareto", str(tmp_path / "t" / "pareto.png")])
    assert (tmp_path / "t" / "tables.md").read_text() == table
    assert (tmp_path / "t" / "sweep.png").stat().st_size > 5000
    assert (tmp_path / "t" / "pareto.png").stat().st_size > 5000
    # neither in metrics.json nor beside it: the error names the file
    _metrics(tmp_path / "4", "FixedHorizon(s=7, num_samples=1)", (1, 1), 2)
    with pytest.raises(ValueError, match=r"4/metrics.json: no strategy_config"):
        load_runs(tmp_path)


def test_evaluate_records_multi_view_videos(tiny_checkpoint, tmp_path):
    import imageio.v3 as iio

    from tdhd_rl.evaluate import evaluate

    metrics = evaluate(eval_cfg(tiny_checkpoint, tmp_path, "fixed", **S5, **{"video.episodes": 1, "video.scale": 1}))
    assert list(metrics["videos"]) == ["videos/env0_episode0.gif"]
    frames = iio.imread(tmp_path / "videos" / "env0_episode0.gif")
    # three 16x16 views side by side under a caption band; every 2nd step of a 30-step episode + the last
    assert frames.shape[1:] == (12 + 16 + 4, 3 * 16 + 4 * 2, 3) and 2 <= frames.shape[0] <= 16
    with pytest.raises(ValueError, match="video.every must be a positive integer, got 0"):
        evaluate(eval_cfg(tiny_checkpoint, tmp_path, "fixed", **S5, **{"video.every": 0}))


@pytest.mark.slow
def test_multi_sync_collector_gives_the_same_bookkeeping(tiny_checkpoint, tmp_path):
    import csv

    from tdhd_rl.evaluate import evaluate

    metrics = evaluate(eval_cfg(tiny_checkpoint, tmp_path, "fixed", **S5, episodes=4, num_envs=2, collector="multi_sync",
                                **{"video.episodes": 1}))
    assert metrics["episodes"] == 4 and metrics["rates"]["reach"]["trials"] == 4
    assert metrics["mean_exec_len"]["reach"] == 5.0
    envs = sorted(int(r["env"]) for r in csv.DictReader((tmp_path / "episodes.csv").open()))
    assert envs == [0, 0, 1, 1]
    assert list(metrics["videos"]) == ["videos/env0_episode0.gif"]  # written by the worker process


@pytest.mark.slow
def test_multi_sync_app_exits(tmp_path):
    # torchrl's shared-memory weight sync scheme shuts itself down from __del__ at interpreter
    # exit, where starting its queue's feeder thread deadlocks: the app wrote everything and hung
    # (seen with the shipped state checkpoint; the tiny image policy above exited)
    import subprocess
    import sys
    from pathlib import Path

    checkpoint = Path(__file__).resolve().parents[1] / "checkpoints" / "needle_state.pt"
    args = [sys.executable, "-m", "tdhd_rl.evaluate", "collector=multi_sync", "strategy=fixed", "strategy.s=5",
            f"checkpoint={checkpoint}", "env=needle_reach", "env.max_steps=30",
            "episodes=2", "num_envs=2", "chunks_per_batch=2", "threads=2", "video.episodes=0",
            f"hydra.run.dir={tmp_path / 'run'}"]
    try:
        subprocess.run(args, check=True, cwd=tmp_path, capture_output=True, timeout=90)
    except subprocess.TimeoutExpired:
        pytest.fail("python -m tdhd_rl.evaluate collector=multi_sync did not exit within 90 s")
    assert (tmp_path / "run" / "episodes.csv").exists()


def test_unknown_collector_is_named(tiny_checkpoint, tmp_path):
    from tdhd_rl.evaluate import evaluate

    with pytest.raises(ValueError, match="collector must be 'single' or 'multi_sync', got 'ray'"):
        evaluate(eval_cfg(tiny_checkpoint, tmp_path, "fixed", **S5, collector="ray"))


def test_collector_batches_carry_no_policy_internals(tiny_checkpoint, tmp_path):
    import torch

    from tdhd_rl import keys
    from tdhd_rl.evaluate import build, make_collector, validate
    from tdhd_rl.modules import load_policy

    cfg = validate(eval_cfg(tiny_checkpoint, tmp_path, "tdhd", **{"strategy.s_max": 10, "video.episodes": 0}))
    policy = load_policy(cfg["checkpoint"]).eval()
    strategy, makers = build(cfg, policy)
    collector = make_collector(cfg, policy, strategy, makers)
    assert policy.num_samples == strategy.num_samples == 2  # set by the execution stack
    with torch.no_grad():
        batch = next(iter(collector))
    collector.shutdown()
    # the prefix KV cache, its mask and the normalized state stay inside the policy
    assert keys.POLICY not in batch.keys() and keys.POLICY not in batch["next"].keys()
    assert not any(k[0] == keys.POLICY for k in batch.keys(True, True) if isinstance(k, tuple))
    assert keys.SAMPLES in batch.keys(True) and keys.EXEC_REQUESTED in batch["next"].keys(True)
