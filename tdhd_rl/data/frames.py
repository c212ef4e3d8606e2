"""Labelled camera frames for localization pretraining (``python -m tdhd_rl.pretrain`` renders them).

A frame is one observation of a task's scripted-expert episode: the camera views (uint8
``[3, H, W]`` each), the proprioception ``("observation", "state")`` and where the objects are,
noise-free (``("labels", "objects")``, the suite's tracked layout: the needle's midpoint and
tips, the lesion point). The image policy's demonstrations hold few object placements (one per
episode); frames are cheap in new placements, because rendering is what costs and the expert
steps between two frames are physics only: every observation of an episode (its reset
included) is rendered and kept with probability ``render_probability``, all others are not
rendered at all (the env's ``"render_observation"`` flag).

With ``takeover.checkpoint`` (a policy.pt), a learned policy drives the first ``k`` steps of
each episode (``k`` uniform in ``[0, takeover.max_step]``, its first ``takeover.execute``
actions per chunk, :class:`~tdhd_rl.envs.PolicyTakeover`) and the expert the rest: frames of the
states the policy itself reaches (jaws hovering beside the needle, ...), which expert episodes
never show, labelled alike (DAgger for perception: the simulator labels any state). While the
policy drives every observation is rendered (it reads the views); frames are kept with the same
probability throughout, and ``/policy_driving`` says which were the policy's.

Frames are written in shards, ``<frames_dir>/<task>/shard_<i>.hdf5`` of ``episodes_per_shard``
episodes each, atomically; a shard on disk is kept, so re-running the same command completes
the set. A shard's split (``attrs["split"]``) follows its index: the first ``train_fraction`` of
the shards are ``"train"``, the rest ``"val"``.

    /images/<camera>   (N, 3, H, W) uint8
    /state             (N, S) float32   the proprioception
    /labels/objects    (N, D) float32   the tracked layout, noise-free [m]
    /episode_seed      (N,) int64       the episode's seed
    /step              (N,) int64       its observation index (0: the reset)
    /policy_driving    (N,) bool        whether the state is one the takeover policy reached (steps
                                        1..k of its episode; the reset and the expert's part: False)
    attrs: format, suite, task, split, image_size, tracked_layout (JSON), render_probability, episodes,
           takeover_checkpoint (JSON: null or the path), takeover_execute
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

__all__ = ["FRAMES_FORMAT", "POLICY_DRIVING", "frame_shard_path", "frame_shards", "is_complete_shard", "load_frames", "render_shard", "shard_seed", "shard_split"]

FRAMES_FORMAT = "tdhd_rl-frames-1"
POLICY_DRIVING = "policy_driving"  #: load_frames' key: the frame's state was reached by the takeover policy
_ENVS: dict = {}  #: per worker process: (task, image size) -> env


def frame_shard_path(frames_dir, task: str, index: int) -> Path:
    return Path(frames_dir) / task / f"shard_{index:05d}.hdf5"


def shard_seed(seed: int, task_index: int, shard: int, episodes_per_shard: int, episode: int) -> int:
    """The seed of episode ``episode`` of shard ``shard`` of the ``task_index``-th task."""
    return int(seed) + 1_000_000 * task_index + shard * episodes_per_shard + episode


def shard_split(index: int, shards: int, train_fraction: float) -> str:
    return "train" if index < round(train_fraction * shards) else "val"


def _frame(td, seed: int, step: int, policy_driving: bool = False) -> dict:
    obs = td[keys.OBSERVATION]
    return {
        "images": {cam: obs["image", cam].numpy().copy() for cam in keys.CAMERAS},
        "state": obs["state"].numpy().astype(np.float32),
        "labels": td[keys.PRIVILEGED, "tracked"].numpy().astype(np.float32),
        "seed": seed,
        "step": step,
        "policy_driving": policy_driving,
    }


def _takeover_step(takeover: dict | None, task: str, seed: int) -> int:
    """Steps the takeover policy drives in the episode of ``seed`` (0 without one)."""
    if not takeover or not takeover.get("checkpoint"):
        return 0
    limit = takeover["max_step"][task] if isinstance(takeover["max_step"], dict) else takeover["max_step"]
    # its own stream: the frames' render draws stay those of the expert-only shards
    return int(np.random.default_rng([seed, 1]).integers(0, int(limit) + 1))


def _stack(rows: list, shape: tuple, dtype) -> np.ndarray:
    """``rows`` stacked ``[N, *shape]`` (an empty ``[0, *shape]`` for a shard that drew no frame)."""
    return np.stack(rows).astype(dtype, copy=False) if rows else np.zeros((0, *shape), dtype)


def render_shard(job: tuple) -> dict:
    """Render shard ``shard`` of ``task`` (worker side): ``job = (cfg, task_index, task, shard)``
    with ``cfg`` holding ``frames_dir``, ``suite``, ``image_size``, ``seed``,
    ``episodes_per_shard``, ``shards_per_task``, ``train_fraction`` and ``render_probability``."""
    from tdhd_rl.envs import PolicyTakeover, make_env, make_expert
    from tdhd_rl.observation import check_env_serves
    from tdhd_rl.transforms import checkpoint_chunk_policy

    cfg, task_index, task, shard = job
    torch.set_num_threads(1)
    size = tuple(int(v) for v in cfg["image_size"])
    env = _ENVS.get((task, size))
    if env is None:
        env = _ENVS[(task, size)] = make_env(task, privileged=True, image_size=size, observation="image+state")
    expert = make_expert(env)
    takeover = cfg.get("takeover") or {}
    chunk_policy = None
    if takeover.get("checkpoint"):
        chunk_policy = checkpoint_chunk_policy(str(takeover["checkpoint"]), int(takeover["execute"]))
        check_env_serves(env, chunk_policy.module[0].config, checkpoint=takeover["checkpoint"], observation="image+state")
    p = float(cfg["render_probability"])
    frames = []
    for episode in range(int(cfg["episodes_per_shard"])):
        seed = shard_seed(cfg["seed"], task_index, shard, int(cfg["episodes_per_shard"]), episode)
        rng = np.random.default_rng(seed)
        start = _takeover_step(takeover, task, seed)
        driver = expert if chunk_policy is None else PolicyTakeover(expert, chunk_policy, takeover_step=start,
                                                                    execute=int(takeover["execute"]))
        env.set_seed(seed)
        td = env.reset()
        step = 0
        if rng.random() < p:
            frames.append(_frame(td, seed, step))
        while not bool(td[keys.DONE]):
            td = driver(td)
            keep = bool(rng.random() < p)
            # the policy reads the views of every state it drives from
            td.set(keys.RENDER, torch.tensor(keep or step + 1 < start))
            td = env.step(td)["next"]
            step += 1
            if keep:  # (an episode's last observation is rendered anyway; kept only if drawn)
                frames.append(_frame(td, seed, step, step <= start))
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
        f.create_dataset("policy_driving", data=np.asarray([fr["policy_driving"] for fr in frames], dtype=bool))
        f.attrs.update(format=FRAMES_FORMAT, suite=cfg["suite"], task=task, split=split, image_size=list(size),
                       tracked_layout=json.dumps([list(e) for e in env.suite.tracked_layout]),
                       render_probability=p, episodes=int(cfg["episodes_per_shard"]),
                       takeover_checkpoint=json.dumps(takeover.get("checkpoint")),
                       takeover_execute=int(takeover.get("execute") or 0))
    return {"task": task, "shard": shard, "frames": len(frames)}


def is_complete_shard(path: Path) -> bool:
    """Whether ``path`` is a readable frame shard (a crash leaves only ``.shard_*.tmp`` strays)."""
    return _shard_split_attr(path) is not None


def frame_shards(frames_dirs, split: str) -> list[Path]:
    """The complete shards of ``split`` (``"train"`` or ``"val"``, their ``attrs["split"]``) in the
    frames folder(s) ``frames_dirs`` (one path or a list), every task's, in a stable order. A
    folder without any shard is an error naming it."""
    dirs = [frames_dirs] if isinstance(frames_dirs, (str, Path)) else list(frames_dirs)
    found = []
    for folder in dirs:
        splits = {path: _shard_split_attr(path) for path in sorted(Path(folder).glob("*/shard_*.hdf5"))}
        splits = {path: s for path, s in splits.items() if s is not None}
        if not splits:
            raise FileNotFoundError(f"no frame shards in {folder} (render them with python -m tdhd_rl.pretrain frames_dir={folder} steps=0).")
        found += [path for path, s in splits.items() if s == split]
    return found


def _shard_split_attr(path: Path) -> str | None:
    """A complete shard's ``attrs["split"]`` (None for anything else)."""
    try:
        with h5py.File(path, "r") as f:
            return f.attrs["split"] if f.attrs.get("format") == FRAMES_FORMAT else None
    except (OSError, KeyError):
        return None


def load_frames(paths, *, cameras=keys.CAMERAS) -> tuple[TensorDict, tuple]:
    """The frames of the shards ``paths`` as one TensorDict ``[N]`` (the policy's keys:
    ``keys.camera_key(cam)``, ``keys.STATE``, ``keys.OBJECT_LABELS``; and :data:`POLICY_DRIVING`)
    and their tracked layout.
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
            driving = f["policy_driving"][()] if "policy_driving" in f else np.zeros(n, dtype=bool)  # (shards before takeover)
            td = TensorDict({keys.STATE: torch.from_numpy(f["state"][()]),
                             keys.OBJECT_LABELS: torch.from_numpy(f["labels/objects"][()]),
                             POLICY_DRIVING: torch.from_numpy(driving)}, batch_size=[n])
            for cam in cameras:
                td[keys.camera_key(cam)] = torch.from_numpy(f[f"images/{cam}"][()])
            parts.append(td)
    if not parts:
        raise ValueError(f"no frames in the {len(list(paths))} shard(s) given.")
    return torch.cat(parts), layout
