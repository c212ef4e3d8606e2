"""``python -m tdhd_rl.deploy``: a trained policy and a horizon strategy on the hardware env.

    python -m tdhd_rl.deploy                                   # dry run: the emulator backend
    python -m tdhd_rl.deploy env.backend=realman env.addresses.left=[10.0.0.2,8080] ...

Every action passes the hardware env's safety layer (docs/hardware.md); a fault stops the arms
and ends the episode with a clear error.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from torchrl.envs import TransformedEnv

from tdhd_rl import keys
from tdhd_rl._io import write_text_atomic
from tdhd_rl.config_schema import DeployConfig, checked
from tdhd_rl.modules import compiled, load_policy
from tdhd_rl.observation import check_env_serves, env_observation
from tdhd_rl.transforms import JawClosureHold, execution_stack

log = logging.getLogger(__name__)


def validate(cfg) -> dict:
    """The config checked (types and ranges: :class:`DeployConfig`; the checkpoint here)."""
    cfg = checked(DeployConfig, cfg)
    if not Path(cfg["checkpoint"]).exists():
        raise FileNotFoundError(f"checkpoint {cfg['checkpoint']} does not exist")
    return cfg


def build(cfg: dict):
    """(env under the execution stack: executor + unnormalizer + strategy, policy).

    The env's observation mode is ``env.observation``, or the checkpoint's when it is null (the
    default); one that lacks a group the checkpoint reads fails, naming both."""
    policy = load_policy(cfg["checkpoint"]).eval()
    if cfg.get("compile"):
        compiled(policy, key="compile")
    strategy = instantiate(cfg["strategy"])
    env_cfg = dict(cfg["env"])
    observation = env_observation(policy.observation, env_cfg.pop("observation", None), checkpoint=cfg["checkpoint"])
    if policy.config.reads_image and tuple(env_cfg.get("image_size", policy.config.image_size)) != tuple(policy.config.image_size):
        raise ValueError(f"env.image_size {tuple(env_cfg['image_size'])} differs from the policy's {tuple(policy.config.image_size)}")
    if observation != "image":
        env_cfg["observation"] = observation  # "image" is every env's default
    base = instantiate(env_cfg, _convert_="all")
    try:
        check_env_serves(base, policy.config, checkpoint=cfg["checkpoint"], observation=observation)
    except BaseException:
        base.close()
        raise
    hold = JawClosureHold(cfg["jaw_hold"]) if cfg.get("jaw_hold") else None
    env = TransformedEnv(base, execution_stack(policy, strategy, hold_steps=cfg["hold_steps"], jaw_hold=hold))
    return env, policy


def check_latency(env, policy, repeats: int = 8) -> float:
    """Time the policy on a fake observation; refuse to run when a chunk's inference (the
    arms receive no command meanwhile) would trip the watchdog. Returns the median [s]."""
    import time

    base = env.base_env
    td = env.fake_tensordict().exclude("next")
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            t = time.perf_counter()
            policy(td.clone())
            times.append(time.perf_counter() - t)
    typical = float(np.median(times[1:]))  # the first call warms up
    budget = base.watchdog.timeout - 1.0 / base.hw.control_hz
    if typical > budget:
        raise RuntimeError(
            f"policy inference takes {typical * 1e3:.1f} ms per chunk (median), longer than the watchdog allows between "
            f"two commands ({base.watchdog.timeout * 1e3:.1f} ms timeout - one {1e3 / base.hw.control_hz:.1f} ms period): "
            f"set env.hardware.watchdog_timeout >= {(typical * 2 + 1.0 / base.hw.control_hz):.3f} (or use a faster machine)"
        )
    return typical


def run(cfg) -> list[dict]:
    cfg = validate(cfg)
    torch.set_num_threads(int(cfg["threads"]))
    env, policy = build(cfg)
    base = env.base_env
    try:
        latency = check_latency(env, policy)
    except BaseException:
        env.close()
        raise
    log.info("policy inference: %.1f ms per chunk (median)", latency * 1e3)
    out = Path(cfg["out_dir"])
    episodes = []
    try:
        for e in range(cfg["episodes"]):
            max_chunks = base.max_steps  # at least one step per chunk
            with torch.no_grad():
                rollout = env.rollout(max_chunks, policy, break_when_any_done=True)
            nxt = rollout["next"]
            steps = int(nxt[keys.EXEC_STEPS].sum())
            summary = {
                "episode": e,
                "steps": steps,
                "chunks": int(rollout.shape[0]),
                "mean_exec_len": float(nxt[keys.EXEC_REQUESTED].float().mean()),
                "success": {s: bool(nxt[keys.SUCCESS, s].any()) for s in base.stages},
                "safety_clamped_chunks": {f: int(nxt[keys.SAFETY, f].sum()) for f in nxt[keys.SAFETY].keys()},  # noqa: SIM118 - a TensorDict
                "overruns": int(base.pacer.overruns),
                "retries": int(base.retries),
            }
            episodes.append(summary)
            log.info("episode %d: %s", e, summary)
            print(json.dumps(summary))
    finally:
        env.close()
    write_text_atomic(out / "episodes.json", json.dumps(episodes, indent=2))
    return episodes


@hydra.main(config_path="../conf", config_name="deploy", version_base=None)
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
