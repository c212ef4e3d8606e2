"""Evaluation: the paper's hierarchical rates with Wilson intervals, and the evaluate app."""
import json

import numpy as np
import pytest

from tdhd_rl.metrics import hierarchical_rates, wilson_interval

STAGES = ("reach", "pick", "regrasp")


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(10, 20)
    assert lo == pytest.approx(0.2993, abs=1e-4) and hi == pytest.approx(0.7007, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="11 of 10"):
        wilson_interval(11, 10)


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
def tiny_checkpoint(tmp_path_factory):
    from tdhd_rl.modules import make_policy, save_policy

    policy = make_policy(dict(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], width=32, expert_width=32,
                              depth=2, heads=2, head_dim=16, horizon=12, num_steps=2, tokens_per_view=4), seed=0)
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
            f"+out={out_dir}", *[f"{k}={v}" for k, v in overrides.items()]])
    cfg = OmegaConf.to_container(cfg, resolve=False)
    cfg["out_dir"] = str(out_dir)
    cfg.pop("out")
    return cfg


@pytest.mark.parametrize("strategy", ["tdhd", "fixed_s5"])
def test_evaluate_app_writes_the_tables(tiny_checkpoint, tmp_path, strategy):
    from tdhd_rl.evaluate import evaluate

    cfg = eval_cfg(tiny_checkpoint, tmp_path, strategy, **{"strategy.s_max": 10} if strategy == "tdhd" else {})
    metrics = evaluate(cfg)
    assert metrics["episodes"] == 3
    assert set(metrics["rates"]) == {"reach", "e2e"}
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["rates"]["reach"]["trials"] == 3
    rows = (tmp_path / "chunks.csv").read_text().splitlines()
    lens = [int(r.split(",")[3]) for r in rows[1:]]
    assert lens and all(1 <= n <= (10 if strategy == "tdhd" else 5) for n in lens)
    if strategy == "fixed_s5":
        assert set(lens) == {5}
    assert "| strategy |" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "exec_len_divergence.png").stat().st_size > 1000
    assert np.load(tmp_path / "divergence.npy").shape == (len(lens), 12)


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

    for strategy in ("fixed_s5", "fixed_s10"):
        evaluate(eval_cfg(tiny_checkpoint, tmp_path / strategy, strategy, episodes=2))
    table = summarize(tmp_path)
    assert table.count("FixedHorizon(s=") == 2 and "| reach | e2e |" in table
    with pytest.raises(FileNotFoundError, match="no metrics.json"):
        summarize(tmp_path / "empty")


@pytest.mark.parametrize("name", ["ablation", "table1"])
def test_experiment_configs_compose(name):
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=[f"+experiment={name}"], return_hydra_config=True)
    assert cfg.env.name == "needle" and cfg.episodes == 50
    assert "tdhd" in cfg.hydra.sweeper.params.strategy


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["basic", "joblib"])
def test_multirun_cli_and_summarize(tiny_checkpoint, tmp_path, launcher):
    import subprocess
    import sys

    args = [sys.executable, "-m", "tdhd_rl.evaluate", "--multirun", f"hydra/launcher={launcher}",
            "strategy=fixed_s5,fixed_s10", f"checkpoint={tiny_checkpoint}", "env=needle_reach",
            "env.image_size=[16,16]", "env.max_steps=30", "episodes=2", "chunks_per_batch=2", "threads=1",
            f"hydra.sweep.dir={tmp_path / 'sweep'}"]
    subprocess.run(args, check=True, cwd=tmp_path, capture_output=True)
    out = subprocess.run([sys.executable, "-m", "tdhd_rl.summarize", str(tmp_path / "sweep")], check=True,
                         capture_output=True, text=True).stdout
    assert "FixedHorizon(s=5" in out and "FixedHorizon(s=10" in out


def test_each_env_contributes_its_quota(tiny_checkpoint, tmp_path):
    import csv

    from tdhd_rl.evaluate import evaluate

    evaluate(eval_cfg(tiny_checkpoint, tmp_path, "fixed_s5", episodes=5, num_envs=2))
    envs = [int(r["env"]) for r in csv.DictReader((tmp_path / "episodes.csv").open())]
    assert sorted(envs) == [0, 0, 0, 1, 1]
