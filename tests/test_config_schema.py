"""The apps' structured configs: types from the schema, ranges from __post_init__, errors that
name the key and the value, and schema defaults equal to what conf/<app>.yaml documents."""
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from tdhd_rl import config_schema
from tdhd_rl.config_schema import checked

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
SCHEMAS = {"evaluate": config_schema.EvaluateConfig, "deploy": config_schema.DeployConfig,
           "collect": config_schema.CollectConfig, "train": config_schema.TrainConfig,
           "pretrain": config_schema.PretrainConfig, "calibrate": config_schema.CalibrateConfig}


def composed(app, *overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name=app, overrides=list(overrides))


def _leaves(node, prefix=""):
    for key, value in node.items():
        if isinstance(value, dict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


@pytest.mark.parametrize("app", sorted(SCHEMAS))
def test_the_yaml_documents_the_schema_defaults(app):
    yaml = OmegaConf.to_container(OmegaConf.load(Path(CONF) / f"{app}.yaml"), resolve=False)
    defaults = OmegaConf.to_container(OmegaConf.structured(SCHEMAS[app]), resolve=False)
    assert "_schema" in str(yaml["defaults"][0])  # the schema is the base of the primary config
    flat = dict(_leaves(defaults))
    for key, value in _leaves({k: v for k, v in yaml.items() if k not in ("defaults", "hydra")}):
        if isinstance(value, str) and "${hydra:" in value:
            continue  # the run's folder: only known inside a Hydra run
        assert key in flat, f"{app}.yaml: {key} is not in {SCHEMAS[app].__name__}"
        assert flat[key] == value, f"{app}.yaml says {key}: {value!r}, {SCHEMAS[app].__name__} {flat[key]!r}"


@pytest.mark.parametrize("app, override, key", [
    ("evaluate", "episodes=abc", "episodes"), ("evaluate", "num_envs=two", "num_envs"),
    ("evaluate", "video.every=1.5", "video.every"), ("collect", "workers=abc", "workers"),
    ("collect", "perturb.rate=high", "perturb.rate"), ("train", "lr=fast", "lr"), ("train", "steps=1e9x", "steps"),
    ("calibrate", "observations=abc", "observations"), ("deploy", "hold_steps=abc", "hold_steps"),
])
def test_a_value_of_the_wrong_type_is_named_when_composing(app, override, key):
    with pytest.raises(Exception) as err:
        composed(app, override)
    value = override.split("=", 1)[1]
    message = f"{err.value}\n{err.value.__cause__}"
    assert f"full_key: {key}" in message and value in message


@pytest.mark.parametrize("app, overrides, match", [
    ("evaluate", ["episodes=0"], "episodes must be a positive integer, got 0"),
    ("evaluate", ["num_envs=-1"], "num_envs must be a positive integer, got -1"),
    ("evaluate", ["collector=foo"], "collector must be 'single' or 'multi_sync', got 'foo'"),
    ("evaluate", ["video.episodes=-1"], "video.episodes must be a non-negative integer, got -1"),
    ("collect", ["episodes_per_task=0"], r"episodes_per_task must be an integer in \[1, 1000\], got 0"),
    ("collect", ["perturb.rate=1.5"], r"perturb.rate must be in \[0, 1\], got 1.5"),
    ("collect", ["takeover.execute=0"], "takeover.execute must be a positive integer, got 0"),
    ("train", ["steps=0"], "steps must be a positive integer, got 0"),
    ("train", ["ema_decay=1.0"], r"ema_decay must be in \[0, 1\), got 1.0"),
    ("train", ["logger=wandb"], "logger must be 'csv' or 'tensorboard', got 'wandb'"),
    ("calibrate", ["quantile=0"], r"quantile must be in \(0, 1\], got 0.0"),
    ("calibrate", ["s_min=30"], r"s_min \(30\) must not exceed s_max \(25\)"),
    ("deploy", ["episodes=0"], "episodes must be a positive integer, got 0"),
    ("deploy", ["hold_steps=-1"], "hold_steps must be a non-negative integer, got -1"),
])
def test_a_value_out_of_range_is_named(app, overrides, match):
    cfg = composed(app, *overrides, *(["out_dir=/tmp/x"] if app in ("evaluate", "deploy") else ["out=/tmp/x.yaml"] if app == "calibrate" else []))
    with pytest.raises(ValueError, match=match):
        checked(SCHEMAS[app], cfg)


def test_plain_dicts_get_the_schema_defaults_and_checks():
    cfg = checked(config_schema.CollectConfig, {"tasks": ["needle_reach"], "out_dir": "x"})
    assert cfg["perturb"] == {"rate": 0.0, "scale": 0.003, "start_steps": 0} and cfg["workers"] == 2
    with pytest.raises(Exception, match="full_key: episodes"):
        checked(config_schema.EvaluateConfig, {"episodes": "abc"})
    with pytest.raises(Exception, match="speed"):  # an unknown key
        checked(config_schema.TrainConfig, {"speed": 3})


def test_the_app_reports_a_bad_value_on_the_command_line(tmp_path):
    bad = subprocess.run([sys.executable, "-m", "tdhd_rl.evaluate", "episodes=abc", f"hydra.run.dir={tmp_path}"],
                         cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode != 0 and "episodes" in bad.stderr and "'abc'" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "tdhd_rl.evaluate", "num_envs=-1", f"hydra.run.dir={tmp_path}"],
                         cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode != 0 and "num_envs must be a positive integer, got -1" in bad.stderr
