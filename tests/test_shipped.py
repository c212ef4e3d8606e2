"""The shipped checkpoints and their calibrated TDHD thresholds (made by `make train-demo` and
`make train-tissue`)."""
import json
from pathlib import Path

import pytest
import yaml
from hydra.utils import instantiate

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "checkpoints" / "pi0_needle.pt"
SUITES = ["needle", "tissue"]


def shipped(suite):
    return (ROOT / "checkpoints" / f"pi0_{suite}.pt", ROOT / "conf" / "strategy" / f"tdhd_pi0_{suite}.yaml",
            ROOT / "docs" / "calibration" / f"tdhd_pi0_{suite}.json")


@pytest.mark.parametrize("suite", SUITES)
def test_checkpoint_is_small_and_loads(suite):
    from tdhd_rl.modules import load_policy

    checkpoint, _, _ = shipped(suite)
    assert checkpoint.stat().st_size <= 20 * 2 ** 20
    policy = load_policy(checkpoint)
    assert policy.config.variant == "pi0" and policy.config.horizon == 50
    assert tuple(policy.config.image_size) == (64, 64)
    # its tokenizer knows its suite's instructions
    from tdhd_rl.envs.tasks import instructions

    for text in instructions([suite]):
        policy.tokenizer.encode(text, strict=True)


@pytest.mark.parametrize("suite", SUITES)
def test_calibrated_strategy_matches_its_report(suite):
    from tdhd_rl.transforms import TDHDTransform

    _, strategy_path, report_path = shipped(suite)
    strategy = instantiate(yaml.safe_load(strategy_path.read_text()))
    report = json.loads(report_path.read_text())
    assert isinstance(strategy, TDHDTransform) and strategy.num_samples == 2
    assert strategy.theta_abs == pytest.approx(report["theta_abs"]) and strategy.r_thresh == pytest.approx(report["r_thresh"])
    assert f"checkpoint=runs/pi0_{suite}/policy.pt" in strategy_path.read_text()  # the recorded command's run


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


# -- the tracked-state policies (make train-needle-state / train-tissue-state; what make demo runs)
def shipped_state(suite):
    return (ROOT / "checkpoints" / f"{suite}_state.pt", ROOT / "conf" / "strategy" / f"tdhd_{suite}_state.yaml",
            ROOT / "docs" / "calibration" / f"tdhd_{suite}_state.json")


@pytest.mark.parametrize("suite", SUITES)
def test_state_checkpoint_is_small_reads_the_tracked_state_in_the_object_frame(suite):
    from tdhd_rl.envs.tasks import SUITES as REGISTRY, instructions
    from tdhd_rl.modules import load_policy

    checkpoint, _, _ = shipped_state(suite)
    assert checkpoint.stat().st_size <= 10 * 2 ** 20
    policy = load_policy(checkpoint)
    cfg = policy.config
    assert cfg.observation == "state" and cfg.tracked_dim == REGISTRY[suite].tracked_dim and policy.encoder.stem is None
    assert cfg.delta_reference == "object"
    assert cfg.delta_state_dims == REGISTRY[suite].object_frame_dims(cfg.delta_action_dims)
    for text in instructions([suite]):
        policy.tokenizer.encode(text, strict=True)


@pytest.mark.parametrize("suite", SUITES)
def test_state_strategy_is_calibrated_with_top_level_thresholds(suite):
    from tdhd_rl.transforms import TDHDTransform

    _, strategy_path, report_path = shipped_state(suite)
    raw = yaml.safe_load(strategy_path.read_text())
    assert {"theta_abs", "r_thresh", "s_min", "s_max"} <= set(raw)
    strategy = instantiate(raw)
    report = json.loads(report_path.read_text())
    assert isinstance(strategy, TDHDTransform) and strategy.num_samples == 2
    assert strategy.theta_abs == pytest.approx(report["theta_abs"]) and strategy.r_thresh == pytest.approx(report["r_thresh"])
    assert "split=test" in strategy_path.read_text()  # the held-out demonstrations, not the evaluation seeds


# -- the diffusion baselines (make train-<suite>-<family>; docs/results.md, "The paper's diffusion baselines")
BASELINES = [("needle", "rdt"), ("tissue", "rdt")]


@pytest.mark.parametrize("suite,family", BASELINES)
def test_baseline_checkpoint_is_its_family_on_the_state_recipe(suite, family):
    from tdhd_rl.envs.tasks import SUITES as REGISTRY, instructions
    from tdhd_rl.modules import load_policy
    from tdhd_rl.transforms import TDHDTransform

    checkpoint = ROOT / "checkpoints" / f"{suite}_{family}.pt"
    assert checkpoint.stat().st_size <= 10 * 2 ** 20
    policy = load_policy(checkpoint)
    cfg = policy.config
    assert cfg.family == family and cfg.observation == "state" and cfg.horizon == 25
    assert cfg.delta_reference == "object" and cfg.tracked_dim == REGISTRY[suite].tracked_dim
    for text in instructions([suite]):
        policy.tokenizer.encode(text, strict=True)
    strategy_path = ROOT / "conf" / "strategy" / f"tdhd_{suite}_{family}.yaml"
    strategy = instantiate(yaml.safe_load(strategy_path.read_text()))
    report = json.loads((ROOT / "docs" / "calibration" / f"tdhd_{suite}_{family}.json").read_text())
    assert isinstance(strategy, TDHDTransform) and strategy.num_samples == 2
    assert strategy.theta_abs == pytest.approx(report["theta_abs"]) and strategy.r_thresh == pytest.approx(report["r_thresh"])
    text = strategy_path.read_text()  # calibrated on the make target's run or the shipped copy of it, on held-out demonstrations
    assert (f"checkpoint=checkpoints/{suite}_{family}.pt" in text or f"checkpoint=runs/{suite}_{family}/policy.pt" in text)
    assert "split=test" in text


# -- the image policies in the estimated object frame (make train-needle-image / train-tissue-image;
#    their runs in runs/image/<suite>_est; docs/results.md)
@pytest.mark.parametrize("suite", SUITES)
def test_image_checkpoint_reads_the_views_and_is_calibrated(suite):
    from tdhd_rl.envs.tasks import instructions
    from tdhd_rl.modules import load_policy
    from tdhd_rl.transforms import TDHDTransform

    checkpoint = ROOT / "checkpoints" / f"{suite}_image.pt"
    assert checkpoint.stat().st_size <= 20 * 2 ** 20
    policy = load_policy(checkpoint)
    cfg = policy.config
    assert cfg.observation == "image" and policy.encoder.stem is not None and tuple(cfg.image_size) == (64, 64)
    assert cfg.delta_reference == "estimate" and tuple(cfg.estimate_cameras) == ("left_wrist",) and cfg.horizon == 25
    for text in instructions([suite]):
        policy.tokenizer.encode(text, strict=True)
    strategy_path = ROOT / "conf" / "strategy" / f"tdhd_{suite}_image.yaml"
    strategy = instantiate(yaml.safe_load(strategy_path.read_text()))
    report = json.loads((ROOT / "docs" / "calibration" / f"tdhd_{suite}_image.json").read_text())
    assert isinstance(strategy, TDHDTransform) and strategy.num_samples == 2
    assert strategy.theta_abs == pytest.approx(report["theta_abs"]) and strategy.r_thresh == pytest.approx(report["r_thresh"])
    text = strategy_path.read_text()
    # the run the make target copies (the tissue one's after its round of takeover demonstrations)
    run = {"needle": "runs/image/needle_est", "tissue": "runs/image/tissue_est_to1"}[suite]
    assert f"checkpoint={run}/policy.pt" in text and "split=test" in text
