"""The hardware apps: deploy (policy + TDHD on the hardware env) and teleop (recording)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from tdhd_rl.envs.hardware import BACKENDS, make_hardware_env

CONF = str(Path(__file__).resolve().parents[1] / "conf")
CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "pi0_needle.pt"


def cfg_of(app: str, overrides: list[str]) -> dict:
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose(app, overrides=overrides)
    return OmegaConf.to_container(cfg, resolve=False)


def test_hardware_config_composes_and_builds_every_sim_backend():
    for backend in ("sim",):
        cfg = cfg_of("deploy", [f"env.backend={backend}", "env.name=needle_reach"])
        env = instantiate(cfg["env"], _convert_="all")
        assert env.hw.task == "needle_reach" and env.filter.limits.max_joint_velocity == 1.0
        env.close()
    assert set(BACKENDS) == {"realman", "emulator", "sim"}


def test_bad_hardware_configs_fail_before_any_work():
    with pytest.raises(ValueError, match="unknown backend"):
        make_hardware_env("ros")
    with pytest.raises(ValueError, match="addresses"):
        make_hardware_env("realman", addresses={"left": ["10.0.0.2", 8080]})
    with pytest.raises(ValueError, match="cameras"):
        make_hardware_env("realman", addresses={"left": ["10.0.0.2", 8080], "right": ["10.0.0.3", 8080]})
    with pytest.raises(ValueError, match="max_joint_velocity"):
        make_hardware_env("sim", limits={"max_joint_velocity": -1.0})
    with pytest.raises(ValueError, match="unknown task"):
        make_hardware_env("sim", "needle_sew")
    with pytest.raises(ValueError, match="unknown options"):
        make_hardware_env("sim", speed=3)


@pytest.mark.skipif(not CKPT.exists(), reason="the shipped checkpoint is missing")
def test_deploy_runs_the_policy_and_tdhd_on_the_sim_backend(tmp_path):
    from tdhd_rl.deploy import run

    cfg = cfg_of("deploy", ["env.backend=sim", "env.name=needle_reach", "env.hardware.max_steps=40",
                            "env.hardware.watchdog_timeout=5.0", f"checkpoint={CKPT}", f"out_dir={tmp_path}", "threads=1"])
    episodes = run(cfg)
    assert len(episodes) == 1 and episodes[0]["steps"] >= 1
    assert 5 <= episodes[0]["mean_exec_len"] <= 25  # TDHD's s_min .. s_max
    assert json.loads((tmp_path / "episodes.json").read_text()) == episodes


@pytest.mark.skipif(not CKPT.exists(), reason="the shipped checkpoint is missing")
def test_deploy_builds_the_jaw_closure_hold_it_is_asked_for():
    from tdhd_rl.deploy import build
    from tdhd_rl.transforms import JawClosureHold

    for hold, expected in ((0, []), (4, [4])):
        env, _ = build(cfg_of("deploy", ["env.backend=sim", "env.name=needle_reach", f"checkpoint={CKPT}", f"jaw_hold={hold}"]))
        try:
            assert [t.steps for t in env.transform.transforms if isinstance(t, JawClosureHold)] == expected
        finally:
            env.close()


@pytest.mark.skipif(not CKPT.exists(), reason="the shipped checkpoint is missing")
def test_deploy_refuses_a_watchdog_shorter_than_inference(tmp_path):
    from tdhd_rl.deploy import run

    cfg = cfg_of("deploy", ["env.backend=sim", "env.name=needle_reach", "env.hardware.watchdog_timeout=0.034",
                            f"checkpoint={CKPT}", f"out_dir={tmp_path}", "threads=1"])
    with pytest.raises(RuntimeError, match="watchdog_timeout"):
        run(cfg)


def test_teleop_records_trainable_resumable_episodes(tmp_path):
    from tdhd_rl.data.dataset import EpisodeDataset, episode_files
    from tdhd_rl.teleop import run

    # the watchdog is not what this test checks: at its default (two 30 Hz periods) a loaded
    # 2-core machine trips it between two keystrokes
    cfg = cfg_of("teleop", ["env.backend=sim", "env.name=needle_reach", "max_steps=8", "episodes=2", f"out_dir={tmp_path}",
                            "env.hardware.watchdog_timeout=5.0"])
    r, w = os.pipe()
    os.write(w, b"ddww")
    assert len(run(cfg, fd=r)) == 2
    assert run(cfg, fd=r) == []  # complete files are skipped
    files = episode_files(tmp_path, ["needle_reach"], "train")
    assert len(files) == 2
    EpisodeDataset(files, horizon=10)


@pytest.mark.skipif(not CKPT.exists(), reason="the shipped checkpoint is missing")
def test_policy_and_tdhd_episode_through_the_sdk_and_emulator(tmp_path):
    """A full episode of the shipped policy + TDHD: hardware env -> RealManDriver -> the real
    RealMan SDK -> the loopback controller emulator -> the simulated arms, paced at 30 Hz."""
    pytest.importorskip("Robotic_Arm")
    from tdhd_rl.deploy import run

    cfg = cfg_of("deploy", ["env.backend=emulator", "env.name=needle_reach", "env.hardware.max_steps=45",
                            "env.hardware.watchdog_timeout=5.0", f"checkpoint={CKPT}", f"out_dir={tmp_path}", "threads=1"])
    episodes = run(cfg)
    ep = episodes[0]
    assert ep["steps"] >= 1 and ep["chunks"] >= 1
    assert 5 <= ep["mean_exec_len"] <= 25
    assert ep["steps"] == 45 or ep["success"]["reach"]


def test_check_env_specs_on_the_emulator_backend():
    pytest.importorskip("Robotic_Arm")
    from torchrl.envs.utils import check_env_specs

    env = make_hardware_env("emulator", "needle_reach", hardware={"max_steps": 4, "watchdog_timeout": 5.0})
    try:
        check_env_specs(env)
        assert env.driver.connected
    finally:
        env.close()
    assert not env.owned  # the emulator the factory started is stopped with the env
