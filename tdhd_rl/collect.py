"""Collect scripted-expert demonstrations to HDF5: ``python -m tdhd_rl.collect``.

Resumable: episodes already on disk are skipped and stray temporary files of a crashed run are
removed, so re-running the same command completes the set. Parallel across processes, with a
progress bar. Only successful episodes are kept; attempts are counted in ``collection.json``.
"""
from __future__ import annotations

import json
import logging
import multiprocessing as mp
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig
from tqdm import tqdm

from tdhd_rl import keys
from tdhd_rl._io import write_text_atomic
from tdhd_rl.config_schema import CollectConfig, checked
from tdhd_rl.observation import check_env_serves, union_mode

log = logging.getLogger(__name__)
_ENVS: dict = {}  #: per worker process: (task, image size, observation, tracker) -> env


def episode_path(out_dir: Path, task: str, index: int) -> Path:
    return out_dir / task / f"episode_{index}.hdf5"


def episode_seed(cfg, task_index: int, attempt: int, index: int) -> int:
    return int(cfg["seed"]) + 10_000 * task_index + 1_000 * attempt + index


def collect_one(job: tuple) -> dict:
    """Record episode ``index`` of ``task``: expert attempts until one succeeds (worker side)."""
    from tdhd_rl.data import episode_from_rollout, write_episode
    from tdhd_rl.envs import PerturbedExpert, PolicyTakeover, make_env, make_expert
    from tdhd_rl.transforms import checkpoint_chunk_policy

    cfg, task_index, task, index = job
    torch.set_num_threads(1)
    observation = _env_observation(cfg)
    tracker = dict(cfg["tracker"])
    cache = (task, tuple(cfg["image_size"]), observation, tuple(sorted(tracker.items())))
    env = _ENVS.get(cache)
    if env is None:
        env = _ENVS[cache] = make_env(task, privileged=True, image_size=tuple(cfg["image_size"]),
                                      observation=observation, tracker=tracker)
    expert = make_expert(env)
    takeover = cfg["takeover"]
    chunk_policy = checkpoint_chunk_policy(str(takeover["checkpoint"]), int(takeover["execute"])) if takeover["checkpoint"] else None
    if chunk_policy is not None:
        check_env_serves(env, chunk_policy.module[0].config, checkpoint=takeover["checkpoint"], observation=observation)
    for attempt in range(int(cfg["max_attempts"])):
        seed = episode_seed(cfg, task_index, attempt, index)
        env.set_seed(seed)
        policy, start, extra = expert, 0, {}
        if chunk_policy is not None:
            # the learned policy drives for a random number of steps, then the expert takes over
            start = int(np.random.default_rng(seed).integers(0, takeover["max_step"][task] + 1))
            policy = PolicyTakeover(expert, chunk_policy, takeover_step=start, execute=int(takeover["execute"]))
            extra = dict(takeover_checkpoint=str(takeover["checkpoint"]), takeover_step=start,
                         takeover_execute=int(takeover["execute"]))
        elif cfg["perturb"]["rate"] > 0 or cfg["perturb"]["start_steps"] > 0:
            policy = PerturbedExpert(expert, seed=seed, **cfg["perturb"])
        rollout = env.rollout(env.max_steps, policy)
        if rollout.shape[0] <= start:
            continue  # the episode ended while the learned policy drove: nothing of the expert's to keep
        rollout = rollout[start:]
        if bool(rollout["next", keys.SUCCESS, env.stages[-1]].any()):
            episode = episode_from_rollout(rollout, env.stages)
            split = "train" if index < round(cfg["train_fraction"] * cfg["episodes_per_task"]) else "test"
            write_episode(
                episode_path(Path(cfg["out_dir"]), task, index),
                episode,
                attrs=dict(task=task, suite=cfg["suite"], seed=seed, split=split, episode=index,
                           instruction=episode["language_instruction"][0], stages=list(env.stages),
                           perturb_rate=cfg["perturb"]["rate"], perturb_scale=cfg["perturb"]["scale"],
                           perturb_start_steps=cfg["perturb"]["start_steps"],
                           tracked_layout=json.dumps([list(e) for e in env.suite.tracked_layout]),
                           **{f"tracker_{k}": v for k, v in tracker.items()}, **extra),
            )
            return {"task": task, "index": index, "attempts": attempt + 1, "steps": rollout.shape[0], "ok": True}
    return {"task": task, "index": index, "attempts": int(cfg["max_attempts"]), "steps": 0, "ok": False}


def _env_observation(cfg) -> str:
    """``make_env``'s observation mode: ``image+state`` for ``observation=image`` (the views and
    the tracked state: one collection serves every mode), ``state`` for ``observation=state``
    (the tracked state only, nothing rendered), joined with what the takeover checkpoint reads
    (``takeover.observation``, set by :func:`validate` from the checkpoint), so the learned
    policy sees what it was trained on."""
    recorded = "state" if cfg["observation"] == "state" else "image+state"
    takeover = cfg["takeover"].get("observation")
    return union_mode(recorded, *([takeover] if takeover else []))


def plan(cfg) -> list[tuple]:
    """The jobs still to do (episodes whose file is missing or unreadable)."""
    from tdhd_rl.data import is_complete
    from tdhd_rl.envs import TASKS

    out_dir = Path(cfg["out_dir"])
    _check_same_split(cfg)
    jobs = []
    for task_index, task in enumerate(cfg["tasks"]):
        if task not in TASKS:  # (validate() checked them; plan() may be called on its own)
            raise ValueError(f"unknown task {task!r} in collect.tasks; choose from {sorted(TASKS)}.")
        folder = out_dir / task
        if folder.exists():
            for stray in folder.glob(".episode_*.tmp"):  # left by a crashed run
                stray.unlink()
        for index in range(int(cfg["episodes_per_task"])):
            if not is_complete(episode_path(out_dir, task, index)):
                jobs.append((cfg, task_index, task, index))
    return jobs


def _check_same_split(cfg) -> None:
    """An episode's split follows its index and the collection's size (the first
    ``train_fraction`` of ``episodes_per_task`` are train): resuming with another size or
    fraction would leave the episodes on disk split by the old one."""
    manifest = Path(cfg["out_dir"]) / "collection.json"
    if not manifest.exists():
        return
    before = json.loads(manifest.read_text())["config"]
    for key in ("episodes_per_task", "train_fraction"):
        if before[key] != cfg[key]:
            raise ValueError(
                f"collect: {key}={cfg[key]} but the collection in {cfg['out_dir']} was made with {key}={before[key]} "
                f"({manifest}); its episodes are split by that. Collect into a new out_dir, or pass {key}={before[key]}.")


def validate(cfg) -> dict:
    """The config checked (types and ranges: :class:`~tdhd_rl.config_schema.CollectConfig`; the
    suite's tasks and the takeover settings here), as a plain dict."""
    from tdhd_rl.envs.tasks import resolve_tasks

    cfg = checked(CollectConfig, cfg)
    try:
        cfg["tasks"] = resolve_tasks(cfg["suite"], cfg["tasks"])
    except ValueError as err:
        raise ValueError(f"collect: {err}") from None
    from tdhd_rl.envs.tracking import Tracker

    try:
        Tracker(**cfg["tracker"])
    except ValueError as err:
        raise ValueError(f"collect.tracker: {err}") from None
    perturb, takeover = cfg["perturb"], cfg["takeover"]
    if takeover["checkpoint"] is not None:
        if perturb["rate"] > 0 or perturb["start_steps"] > 0:
            raise ValueError("takeover.checkpoint and perturb.* both set: choose one way of leaving the expert's path.")
        resolve_takeover(takeover, cfg["tasks"])
    return cfg


def resolve_takeover(takeover: dict, tasks):
    """A ``takeover`` block (:class:`~tdhd_rl.config_schema.TakeoverConfig`, collect's and
    pretrain's) checked in place: its checkpoint exists, ``max_step`` becomes one non-negative
    integer per task, and ``observation`` is what the checkpoint reads (the env the workers
    build must serve it). Returns the checkpoint's :class:`~tdhd_rl.modules.PolicyConfig`."""
    from tdhd_rl.modules import checkpoint_config

    if not Path(takeover["checkpoint"]).is_file():
        raise FileNotFoundError(f"takeover.checkpoint {takeover['checkpoint']} does not exist (train one with python -m tdhd_rl.train).")
    config = checkpoint_config(takeover["checkpoint"])
    takeover["observation"] = config.observation
    limits = takeover["max_step"] if isinstance(takeover["max_step"], dict) else {t: takeover["max_step"] for t in tasks}
    takeover["max_step"] = limits  # per task from here on
    for task in tasks:
        if task not in limits:
            raise ValueError(f"takeover.max_step has no entry for task {task!r} (it has {sorted(limits)}).")
        limit = limits[task]
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 0:
            raise ValueError(f"takeover.max_step for {task} must be a non-negative integer, got {limit!r}.")
    return config


def run(cfg) -> dict:
    cfg = validate(cfg)
    jobs = plan(cfg)
    out_dir = Path(cfg["out_dir"])
    results = []
    if jobs:
        workers = min(cfg["workers"], len(jobs))
        bar = tqdm(total=len(jobs), desc=f"collecting into {out_dir}", unit="episode")
        if workers == 1:
            for job in jobs:
                results.append(collect_one(job))
                bar.update()
        else:
            with mp.get_context("spawn").Pool(workers) as pool:
                for result in pool.imap_unordered(collect_one, jobs):
                    results.append(result)
                    bar.update()
        bar.close()
    summary = _summarize(cfg, results)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_dir / "collection.json", json.dumps(summary, indent=2))
    if cfg.get("export_lerobot"):
        from tdhd_rl.data.dataset import episode_files
        from tdhd_rl.data.lerobot import export_lerobot

        for split in ("train", "test"):
            files = episode_files(out_dir, cfg["tasks"], split)
            if files:
                folder = export_lerobot(files, cfg["export_lerobot"], repo_id=f"tdhd_rl/{cfg['suite']}_{split}")
                log.info("exported %d %s episodes to %s", len(files), split, folder)
    for task, s in summary["tasks"].items():
        log.info("%s: %d/%d episodes on disk, %d recorded now in %d attempts", task, s["on_disk"], cfg["episodes_per_task"], s["recorded"], s["attempts"])
    return summary


def _summarize(cfg, results) -> dict:
    from tdhd_rl.data import is_complete

    previous = {}
    manifest = Path(cfg["out_dir"]) / "collection.json"
    if manifest.exists():
        previous = json.loads(manifest.read_text()).get("tasks", {})
    tasks = {}
    for task in cfg["tasks"]:
        mine = [r for r in results if r["task"] == task]
        before = previous.get(task, {})
        tasks[task] = {
            "on_disk": sum(is_complete(episode_path(Path(cfg["out_dir"]), task, i)) for i in range(cfg["episodes_per_task"])),
            "recorded": before.get("recorded", 0) + sum(r["ok"] for r in mine),
            "attempts": before.get("attempts", 0) + sum(r["attempts"] for r in mine),
            "gave_up": sorted(set(before.get("gave_up", [])) | {r["index"] for r in mine if not r["ok"]}),
        }
    return {"config": cfg, "tasks": tasks}


@hydra.main(version_base="1.3", config_path="../conf", config_name="collect")
def main(cfg: DictConfig) -> None:
    summary = run(cfg)
    for task, s in summary["tasks"].items():
        print(f"{task}: {s['on_disk']} episodes on disk ({s['recorded']} recorded in {s['attempts']} attempts)")


if __name__ == "__main__":
    main()
