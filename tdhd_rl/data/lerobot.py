"""Interop with LeRobot-format data through torchrl's ``LeRobotExperienceReplay``.

- :func:`lerobot_columns` turns our HDF5 episodes into LeRobot's columnar layout
  (``observation.state``, ``observation.images.<cam>``, ``action``, ``episode_index``,
  ``frame_index``, ``task``, ``next.done``), so other people's LeRobot/torchrl pipelines can train
  on our demonstrations (``LeRobotExperienceReplay.from_columns``).
- :func:`export_lerobot` writes them to torchrl's on-disk LeRobot cache (``<root>/<repo_id>``,
  a tensordict memmap) that ``LeRobotExperienceReplay(repo_id, root=root, download=False)``
  loads. It is torchrl's cache of a LeRobot dataset, not LeRobot's own parquet/video files.
- :func:`episodes_from_lerobot` splits a LeRobot-format replay buffer (ours or anyone's, in the
  canonical VLA keys) back into episodes for :class:`~tdhd_rl.data.dataset.EpisodeDataset`.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from torchrl.data.datasets.lerobot import LeRobotExperienceReplay, lerobot_columns_to_tensordict

from tdhd_rl import keys
from tdhd_rl.data.hdf5 import read_episode

__all__ = ["episodes_from_lerobot", "export_lerobot", "lerobot_columns", "to_lerobot_replay"]


def lerobot_columns(files) -> dict:
    """LeRobot columns of a list of episode files, in order (``episode_index`` = position)."""
    parts = [read_episode(f) for f in files]
    if not parts:
        raise ValueError("lerobot_columns got no episode files.")
    columns = {
        "observation.state": torch.cat([p[keys.STATE] for p in parts]),
        "action": torch.cat([p[keys.ACTION] for p in parts]),
        "episode_index": torch.cat([torch.full((p.shape[0],), i, dtype=torch.int64) for i, p in enumerate(parts)]),
        "frame_index": torch.cat([torch.arange(p.shape[0]) for p in parts]),
        "next.done": torch.cat([p["next", keys.DONE] for p in parts]),
        "task": [t for p in parts for t in p[keys.INSTRUCTION]],
    }
    if all(keys.camera_key(keys.EXTERIOR) in p.keys(True) for p in parts):  # (a state-only collection has no views)
        for cam in keys.CAMERAS:
            columns[f"observation.images.{cam}"] = torch.cat([p[keys.camera_key(cam)] for p in parts])
    return columns


def to_lerobot_replay(files, **kwargs) -> LeRobotExperienceReplay:
    """An in-memory ``LeRobotExperienceReplay`` over our episodes."""
    return LeRobotExperienceReplay.from_columns(lerobot_columns(files), **kwargs)


def export_lerobot(files, root: str | Path, *, repo_id: str = "tdhd_rl/needle") -> Path:
    """Write the episodes to torchrl's on-disk LeRobot cache; returns its folder. Atomic: the
    memmap is written to a temporary folder and renamed."""
    root = Path(root)
    target = root / repo_id.replace("/", "_")
    root.mkdir(parents=True, exist_ok=True)
    data = lerobot_columns_to_tensordict(lerobot_columns(files))
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=".export."))
    try:
        data.memmap_(tmp / "data")
        if target.exists():
            shutil.rmtree(target)
        (tmp / "data").rename(target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def episodes_from_lerobot(data: TensorDictBase | LeRobotExperienceReplay) -> list[TensorDict]:
    """Split flat LeRobot-format frames (canonical VLA keys, an ``"episode"`` index) into
    episodes with ``("next", "done")`` at each episode's last frame."""
    if isinstance(data, LeRobotExperienceReplay):
        data = data[:]
    if "episode" not in data.keys():
        raise KeyError("LeRobot-format data needs an 'episode' entry (the episode_index column).")
    episode = data["episode"].reshape(-1)
    episodes = []
    for index in torch.unique_consecutive(episode):
        ep = data[episode == index]
        td = ep.exclude(keys.INSTRUCTION, "episode", "frame", "next")
        done = torch.zeros(ep.shape[0], 1, dtype=torch.bool)
        done[-1] = True
        td["next", keys.DONE] = done
        texts = ep.get(keys.INSTRUCTION)
        td[keys.INSTRUCTION] = NonTensorStack(*(texts.tolist() if hasattr(texts, "tolist") else texts))
        episodes.append(td)
    return episodes
