"""Labelled camera frames for localization pretraining (``python -m tdhd_rl.pretrain`` renders them).

A frame is one observation of a task's scripted-expert episode: the camera views (uint8
``[3, H, W]`` each), the proprioception ``("observation", "state")`` and where the objects are,
noise-free (``("labels", "objects")``, the suite's tracked layout: the needle's midpoint and
tips, the lesion point). The image policy's demonstrations hold few object placements (one per
episode); frames are cheap in new placements, because rendering is what costs and the expert
steps between two frames are physics only: every observation of an episode (its reset
included) is rendered and kept with probability ``render_probability``, all others are not
rendered at all (the env's ``"render_observation"`` flag).

Frames are written in shards, ``<frames_dir>/<task>/shard_<i>.hdf5`` of ``episodes_per_shard``
episodes each, atomically; a shard on disk is kept, so re-running the same command completes
the set. A shard's split (``attrs["split"]``) follows its index: the first ``train_fraction`` of
the shards are ``"train"``, the rest ``"val"``.

    /images/<camera>   (N, 3, H, W) uint8
    /state             (N, S) float32   the proprioception
    /labels/objects    (N, D) float32   the tracked layout, noise-free [m]
    /episode_seed      (N,) int64       the episode's seed
    /step              (N,) int64       its observation index (0: the reset)
    attrs: format, suite, task, split, image_size, tracked_layout (JSON), render_probability, episodes
"""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import torch
from tensordict import TensorDict

from tdhd_rl import keys
from tdhd_rl._io import atomic_path

__all__ = ["FRAMES_FORMAT", "frame_shard_path", "is_complete_shard", "load_frames", "render_shard", "shard_seed", "shard_split"]

FRAMES_FORMAT = "tdhd_rl-frames-1"
_ENVS: dict = {}  #: per worker process: (task, image size) -> env


def frame_shard_path(frames_dir, task: str, index: int) -> Path:
    return Path(frames_dir) / task / f"shard_{index:05d}.hdf5"


def shard_seed(seed: int, task_index: int, shard: int, episodes_per_shard: int, episode: int) -> int:
    """The seed of episode ``episode`` of shard ``shard`` of the ``task_index``-th task."""
    return int(seed) + 1_000_000 * task_index + shard * episodes_per_shard + episode


def shard_split(index: int, shards: int, train_fraction: float) -> str:
    return "train" if index < round(train_fraction * shards) else "val"


def _frame(td, seed: int, step: int) -> dict:
    obs = td[keys.OBSERVATION]
    return {
        "images": {cam: obs["image", cam].numpy().copy() for cam in keys.CAMERAS},
        "state": obs["state"].numpy().astype(np.float32),
        "labels": td[keys.PRIVILEGED, "tracked"].numpy().astype(np.float32),
        "seed": seed,
        "step": step,
    }


def _stack(rows: list, shape: tuple, dtype) -> np.ndarray:
    """``rows`` stacked ``[N, *shape]`` (an empty ``[0, *shape]`` for a shard that drew no frame)."""
    return np.stack(rows).astype(dtype, copy=False) if rows else np.zeros((0, *shape), dtype)


def render_shard(job: tuple) -> dict:
    """Render shard ``shard`` of ``task`` (worker side): ``job = (cfg, task_index, task, shard)``
    with ``cfg`` holding ``frames_dir``, ``suite``, ``image_size``, ``seed``,
    ``episodes_per_shard``, ``shards_per_task``, ``train_fraction`` and ``render_probability``."""
    from tdhd_rl.envs import make_env, make_expert

    cfg, task_index, task, shard = job
    torch.set_num_threads(1)
    size = tuple(int(v) for v in cfg["image_size"])
    env = _ENVS.get((task, size))
    if env is None:
        env = _ENVS[(task, size)] = make_env(task, privileged=True, image_size=size, observation="image+state")
    expert = make_expert(env)
    p = float(cfg["render_probability"])
    frames = []
    for episode in range(int(cfg["episodes_per_shard"])):
        seed = shard_seed(cfg["seed"], task_index, shard, int(cfg["episodes_per_shard"]), episode)
        rng = np.random.default_rng(seed)
        env.set_seed(seed)
        td = env.reset()
        step = 0
        if rng.random() < p:
            frames.append(_frame(td, seed, step))
        while not bool(td[keys.DONE]):
            td = expert(td)
            render = bool(rng.random() < p)
            td.set(keys.RENDER, torch.tensor(render))
            td = env.step(td)["next"]
            step += 1
            if render:  # (an episode's last observation is rendered anyway; kept only if drawn)
                frames.append(_frame(td, seed, step))
    path = frame_shard_path(cfg["frames_dir"], task, shard)
    split = shard_split(shard, int(cfg["shards_per_task"]), float(cfg["train_fraction"]))
    with atomic_path(path, prefix=f".{path.stem}.", suffix=".tmp") as tmp, h5py.File(tmp, "w") as f:
        state_dim = env.observation_spec[keys.STATE].shape[-1]
        label_dim = env.observation_spec[keys.PRIVILEGED, "tracked"].shape[-1]
        for cam in keys.CAMERAS:
            data = _stack([fr["images"][cam] for fr in frames], (3, *size), np.uint8)
            f.create_dataset(f"images/{cam}", data=data, chunks=(1, *data.shape[1:]) if len(data) else None,
                             compression="gzip", compression_opts=4)
        f.create_dataset("state", data=_stack([fr["state"] for fr in frames], (state_dim,), np.float32))
        f.create_dataset("labels/objects", data=_stack([fr["labels"] for fr in frames], (label_dim,), np.float32))
        f.create_dataset("episode_seed", data=np.asarray([fr["seed"] for fr in frames], dtype=np.int64))
        f.create_dataset("step", data=np.asarray([fr["step"] for fr in frames], dtype=np.int64))
        f.attrs.update(format=FRAMES_FORMAT, suite=cfg["suite"], task=task, split=split, image_size=list(size),
                       tracked_layout=json.dumps([list(e) for e in env.suite.tracked_layout]),
                       render_probability=p, episodes=int(cfg["episodes_per_shard"]))
    return {"task": task, "shard": shard, "frames": len(frames)}


def is_complete_shard(path: Path) -> bool:
    """Whether ``path`` is a readable frame shard (a crash leaves only ``.shard_*.tmp`` strays)."""
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("format") == FRAMES_FORMAT
    except (OSError, KeyError):
        return False


def load_frames(paths, *, cameras=keys.CAMERAS) -> tuple[TensorDict, tuple]:
    """The frames of the shards ``paths`` as one TensorDict ``[N]`` (the policy's keys:
    ``keys.camera_key(cam)``, ``keys.STATE``, ``keys.OBJECT_LABELS``) and their tracked layout.
    Shards of different image sizes or layouts are an error naming the file."""
    parts, layout, size = [], None, None
    for path in paths:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FRAMES_FORMAT:
                raise ValueError(f"{path}: not a frame shard of python -m tdhd_rl.pretrain (format {f.attrs.get('format')!r}).")
            mine = tuple(tuple(e) for e in json.loads(f.attrs["tracked_layout"]))
            their_size = tuple(int(v) for v in f.attrs["image_size"])
            if layout is not None and (mine != layout or their_size != size):
                raise ValueError(f"{path}: layout {mine} / image size {their_size}, but the shards before it have {layout} / {size}.")
            layout, size = mine, their_size
            n = f["state"].shape[0]
            if n == 0:
                continue
            td = TensorDict({keys.STATE: torch.from_numpy(f["state"][()]),
                             keys.OBJECT_LABELS: torch.from_numpy(f["labels/objects"][()])}, batch_size=[n])
            for cam in cameras:
                td[keys.camera_key(cam)] = torch.from_numpy(f[f"images/{cam}"][()])
            parts.append(td)
    if not parts:
        raise ValueError(f"no frames in the {len(list(paths))} shard(s) given.")
    return torch.cat(parts), layout
