"""The shipped demo checkpoint and its calibrated TDHD thresholds (made by `make train-demo`)."""
import json
from pathlib import Path

import pytest
import yaml
from hydra.utils import instantiate

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "checkpoints" / "pi0_needle.pt"
STRATEGY = ROOT / "conf" / "strategy" / "tdhd_pi0_needle.yaml"
REPORT = ROOT / "docs" / "calibration" / "tdhd_pi0_needle.json"


def test_checkpoint_is_small_and_loads():
    from tdhd_rl.modules import load_policy

    assert CHECKPOINT.stat().st_size <= 20 * 2 ** 20
    policy = load_policy(CHECKPOINT)
    assert policy.config.variant == "pi0" and policy.config.horizon == 50
    assert tuple(policy.config.image_size) == (64, 64)


def test_calibrated_strategy_matches_its_report():
    from tdhd_rl.transforms import TDHDTransform

    strategy = instantiate(yaml.safe_load(STRATEGY.read_text()))
    report = json.loads(REPORT.read_text())
    assert isinstance(strategy, TDHDTransform) and strategy.num_samples == 2
    assert strategy.theta_abs == pytest.approx(report["theta_abs"]) and strategy.r_thresh == pytest.approx(report["r_thresh"])
    assert "checkpoint=runs/pi0_needle/policy.pt" in STRATEGY.read_text()  # the recorded command's run


def test_demo_pipeline_runs_on_the_shipped_checkpoint(tmp_path):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from tdhd_rl.evaluate import evaluate

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=[
            f"checkpoint={CHECKPOINT}", "strategy=tdhd_pi0_needle", "env.max_steps=20", "episodes=1", "num_envs=1",
            "chunks_per_batch=1", "threads=1", "video.episodes=0", "+out=x"])
    cfg = OmegaConf.to_container(cfg, resolve=False)
    cfg.pop("out")
    cfg["out_dir"] = str(tmp_path)
    metrics = evaluate(cfg)
    assert metrics["episodes"] == 1 and set(metrics["rates"]) >= {"reach", "pick", "regrasp", "e2e"}
    assert metrics["policy"] == "pi0"
