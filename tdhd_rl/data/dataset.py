"""Offline BC data: HDF5 episodes -> per-step samples with H-step chunk targets.

Each sample is the observation at step ``t`` (camera views, state, instruction) with the chunk
target ``a[t .. t+H-1]`` at ``("vla_action", "chunk")`` and ``"action_is_pad"`` marking the steps
past the end of the episode, built by torchrl's :class:`~torchrl.envs.transforms.ActionChunkTransform`.
Samples live in a torchrl ``TensorDictReplayBuffer`` over ``LazyTensorStorage`` (RAM) or
``LazyMemmapStorage`` (disk) for sampling.
"""
from __future__ import annotations

from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.envs.transforms import ActionChunkTransform

from tdhd_rl import keys
from tdhd_rl.data.hdf5 import episode_split, read_episode

__all__ = ["EpisodeDataset", "episode_files"]

_KEEP = [*(keys.camera_key(c) for c in keys.CAMERAS), keys.STATE, keys.CHUNK, keys.ACTION_IS_PAD]


def episode_files(root, tasks, split: str | None) -> list[Path]:
    """The episode files of ``tasks`` under ``root`` (a folder, or a list of folders whose
    episodes are pooled) whose split attribute is ``split`` (all if None)."""
    if not isinstance(root, (str, Path)):
        roots = list(root)
        if not roots:
            raise ValueError("data_dir: got an empty list of dataset folders.")
        return [path for r in roots for path in episode_files(r, tasks, split)]
    files = []
    for task in tasks:
        folder = Path(root) / task
        if not folder.is_dir():
            raise FileNotFoundError(f"no episodes for task {task!r}: {folder} does not exist (run tdhd_rl.collect).")
        for path in sorted(folder.glob("episode_*.hdf5"), key=lambda p: int(p.stem.split("_")[1])):
            if split is None:
                files.append(path)
                continue
            if episode_split(path) == split:
                files.append(path)
    return files


class EpisodeDataset:
    """All samples of a set of episodes, ready to sample batches from.

    Args:
        files: episode files (:func:`episode_files`).
        horizon: chunk length H.

    Keyword Args:
        storage: ``"memory"`` (``LazyTensorStorage``) or a folder for ``LazyMemmapStorage``.
        stride: keep every ``stride``-th step of each episode (consecutive 30 Hz frames are
            nearly identical; DESIGN.md suggests subsampling).
    """

    def __init__(self, files, horizon: int, *, storage: str | Path = "memory", stride: int = 1):
        if not files:
            raise ValueError("EpisodeDataset got no episode files.")
        self._build([read_episode(path) for path in files], horizon, storage, stride)

    @classmethod
    def from_episodes(cls, episodes, horizon: int, *, storage: str | Path = "memory", stride: int = 1) -> EpisodeDataset:
        """From episode TensorDicts ``[T]`` (e.g. :func:`tdhd_rl.data.lerobot.episodes_from_lerobot`)."""
        if not episodes:
            raise ValueError("EpisodeDataset got no episodes.")
        self = cls.__new__(cls)
        self._build(list(episodes), horizon, storage, stride)
        return self

    def _build(self, episodes, horizon, storage, stride) -> None:
        chunker = ActionChunkTransform(chunk_size=horizon)
        self.instructions: list[str] = []
        parts = []
        for ep in episodes:
            td = chunker(ep.select(keys.ACTION, ("next", keys.DONE)).unsqueeze(0)).squeeze(0)
            sample = ep.select(*(k for k in _KEEP if k not in (keys.CHUNK, keys.ACTION_IS_PAD)))
            sample[keys.CHUNK] = td[keys.CHUNK]
            sample[keys.ACTION_IS_PAD] = td[keys.ACTION_IS_PAD]
            ids = []
            for text in ep[keys.INSTRUCTION]:
                if text not in self.instructions:
                    self.instructions.append(text)
                ids.append(self.instructions.index(text))
            sample[keys.INSTRUCTION_ID] = torch.tensor(ids, dtype=torch.int64)
            parts.append(sample[::stride])
        data = torch.cat(parts, 0)
        self.size = data.shape[0]
        self.horizon = horizon
        store = LazyTensorStorage(self.size) if storage == "memory" else LazyMemmapStorage(self.size, scratch_dir=str(storage))
        self.buffer = TensorDictReplayBuffer(storage=store, sampler=RandomSampler(), batch_size=None)
        self.buffer.extend(data)

    def __len__(self) -> int:
        return self.size

    def actions(self) -> torch.Tensor:
        """Every valid target action, for normalization statistics."""
        data = self.buffer[:]
        return data[keys.CHUNK][..., 0, :]

    def delta_targets(self, action_frame) -> torch.Tensor:
        """Every valid chunk step relative to its sample's state (``action_frame.to_delta``),
        for the statistics of a delta-action policy: ``[N_valid, A]``."""
        data = self.buffer[:]
        chunk = action_frame.to_delta(data[keys.CHUNK].float(), data[keys.STATE].float())
        return chunk[~data[keys.ACTION_IS_PAD]]

    def states(self) -> torch.Tensor:
        return self.buffer[:][keys.STATE]

    def with_text(self, batch: TensorDict) -> TensorDict:
        """Attach the instruction strings the policy reads to a sampled batch."""
        ids = batch.get(keys.INSTRUCTION_ID).reshape(-1).tolist()
        batch.set(keys.INSTRUCTION, NonTensorStack(*[self.instructions[i] for i in ids]).reshape(batch.batch_size))
        return batch

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDict:
        index = torch.randint(self.size, (batch_size,), generator=generator)
        return self.with_text(self.buffer[index])

    def batches(self, batch_size: int):
        """The whole dataset in order, in batches (validation)."""
        for start in range(0, self.size, batch_size):
            yield self.with_text(self.buffer[torch.arange(start, min(start + batch_size, self.size))])
