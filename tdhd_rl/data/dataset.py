"""Offline BC data: HDF5 episodes -> per-step samples with H-step chunk targets.

Each sample is the observation at step ``t`` (camera views and/or the tracked object state, as
the dataset's observation mode asks; proprioception; instruction) with the chunk
target ``a[t .. t+H-1]`` at ``("vla_action", "chunk")`` and ``"action_is_pad"`` marking the steps
past the end of the episode, built by torchrl's :class:`~torchrl.envs.transforms.ActionChunkTransform`.
Samples live in a torchrl ``TensorDictReplayBuffer`` over ``LazyTensorStorage`` (RAM) or
``LazyMemmapStorage`` (disk) for sampling.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.envs.transforms import ActionChunkTransform

from tdhd_rl import keys
from tdhd_rl.observation import mode_parts
from tdhd_rl.data.hdf5 import episode_split, read_episode

__all__ = ["EpisodeDataset", "episode_files"]

_CAMERA_KEYS = [keys.camera_key(c) for c in keys.CAMERAS]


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
        observation: what a sample carries beside the proprioception
            (:data:`tdhd_rl.observation.OBSERVATION_MODES`): ``"image"`` (default) the three camera
            views, ``"state"`` the tracked object state (``keys.TRACKED``, ``keys.TRACKED_VALID``)
            and no image (none is read from the files), ``"image+state"`` both. An episode
            without what the mode needs is an error naming it and the missing key; in
            ``"image"`` mode the tracked state is carried too where every episode has it.
        storage: ``"memory"`` (``LazyTensorStorage``) or a folder for ``LazyMemmapStorage``.
        stride: keep every ``stride``-th step of each episode (consecutive 30 Hz frames are
            nearly identical; DESIGN.md suggests subsampling).

    Attributes:
        observation: the mode asked for.
        tracked_dim: D of ``keys.TRACKED`` when the samples carry it, else None.
        tracked_layout: ``((name, size), ...)`` of ``keys.TRACKED`` as the files record it
            (the suite's ``tracked_layout``), or None.
        label_dim: D of ``keys.OBJECT_LABELS`` when every episode records them (they are then
            carried in every mode), else None.
    """

    def __init__(self, files, horizon: int, *, observation: str = "image", storage: str | Path = "memory", stride: int = 1):
        if not files:
            raise ValueError("EpisodeDataset got no episode files.")
        images, _ = mode_parts(observation, name="EpisodeDataset")
        self._build([(str(path), read_episode(path, images=images)) for path in files], horizon, storage, stride, observation)

    @classmethod
    def from_episodes(cls, episodes, horizon: int, *, observation: str = "image", storage: str | Path = "memory",
                      stride: int = 1) -> EpisodeDataset:
        """From episode TensorDicts ``[T]`` (e.g. :func:`tdhd_rl.data.lerobot.episodes_from_lerobot`)."""
        if not episodes:
            raise ValueError("EpisodeDataset got no episodes.")
        self = cls.__new__(cls)
        self._build([(f"episode {i}", ep) for i, ep in enumerate(episodes)], horizon, storage, stride, observation)
        return self

    def _build(self, episodes, horizon, storage, stride, observation) -> None:
        images, tracked = mode_parts(observation, name="EpisodeDataset")
        for name, ep in episodes:
            present = set(ep.keys(True, True))
            if images:
                missing = [k for k in _CAMERA_KEYS if k not in present]
                if missing:
                    raise ValueError(
                        f"{name}: observation={observation!r} needs the camera views, but the episode has no "
                        f"{missing[0]} (/observations/images/{missing[0][-1]}; a collection with observation=state "
                        f"renders nothing and stores no views). Collect with observation=image (the default, which "
                        f"stores the views and the tracked state) or use observation='state'."
                    )
            if tracked and keys.TRACKED not in present:
                raise ValueError(
                    f"{name}: observation={observation!r} needs the tracked object state {keys.TRACKED}, but the "
                    f"episode has none (/observations/tracked): it was recorded before the tracked state was "
                    f"stored, or without a tracker. Re-collect it (python -m tdhd_rl.collect) or use observation='image'."
                )
        # the tracked state rides along wherever every episode has one of the same layout, whatever the mode
        self.observation = observation
        self.tracked_dim, self.tracked_layout = None, None
        if tracked or all(keys.TRACKED in ep.keys(True, True) for _, ep in episodes):
            try:
                self.tracked_dim, self.tracked_layout = _tracked_layout(episodes)
            except ValueError:
                if tracked:
                    raise
        carry = self.tracked_dim is not None
        # the object labels (localization supervision) ride along where every episode has them
        labelled = all(keys.OBJECT_LABELS in ep.keys(True, True) for _, ep in episodes)
        self.label_dim = int(episodes[0][1].get(keys.OBJECT_LABELS).shape[-1]) if labelled else None
        keep = [*(_CAMERA_KEYS if images else []), keys.STATE, *((keys.TRACKED, keys.TRACKED_VALID) if carry else ()),
                *((keys.OBJECT_LABELS,) if labelled else ())]
        chunker = ActionChunkTransform(chunk_size=horizon)
        self.instructions: list[str] = []
        parts = []
        for _, ep in episodes:
            td = chunker(ep.select(keys.ACTION, ("next", keys.DONE)).unsqueeze(0)).squeeze(0)
            sample = ep.select(*keep)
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

    def delta_targets(self, action_frame, *, instructions: bool = False):
        """Every valid chunk step relative to its sample's state, tracked object state or (the
        estimated object frame) object labels (``action_frame.to_delta``), for the statistics of
        a delta-action policy: ``[N_valid, A]``.
        With ``instructions=True`` also the instruction of each (the sample's index in
        :attr:`instructions`, ``[N_valid]``), for per-stage statistics."""
        data = self.buffer[:]
        # the estimated object frame's statistics: against the labels its estimate is trained on
        tracked = data.get(keys.OBJECT_LABELS if action_frame.reference == "estimate" else keys.TRACKED, None)
        chunk = action_frame.to_delta(data[keys.CHUNK].float(), data[keys.STATE].float(),
                                      None if tracked is None else tracked.float())
        valid = ~data[keys.ACTION_IS_PAD]
        if not instructions:
            return chunk[valid]
        return chunk[valid], data[keys.INSTRUCTION_ID].reshape(-1, 1).expand(valid.shape)[valid]

    def states(self) -> torch.Tensor:
        return self.buffer[:][keys.STATE]

    def tracked_states(self) -> torch.Tensor:
        """Every sample's tracked object state where the tracker reported (``keys.TRACKED_VALID``),
        for normalization statistics: ``[N_valid, D]``."""
        if self.tracked_dim is None:
            raise ValueError(f"EpisodeDataset(observation={self.observation!r}): the samples carry no {keys.TRACKED}.")
        data = self.buffer[:]
        return data[keys.TRACKED][data[keys.TRACKED_VALID].reshape(-1)]

    def object_labels(self) -> torch.Tensor:
        """Every sample's object labels ``[N, D]`` (``keys.OBJECT_LABELS``), for their statistics."""
        if self.label_dim is None:
            raise ValueError(
                f"EpisodeDataset: the samples carry no {keys.OBJECT_LABELS} (/labels/objects): the demonstrations were "
                f"recorded before the labels were stored. Re-collect them (python -m tdhd_rl.collect)."
            )
        return self.buffer[:][keys.OBJECT_LABELS]

    def with_text(self, batch: TensorDict) -> TensorDict:
        """Attach the instruction strings the policy reads to a sampled batch."""
        ids = batch.get(keys.INSTRUCTION_ID).reshape(-1).tolist()
        batch.set(keys.INSTRUCTION, NonTensorStack(*[self.instructions[i] for i in ids]).reshape(batch.batch_size))
        return batch

    def sample(self, batch_size: int, generator: torch.Generator | None = None, *, balance: str = "none") -> TensorDict:
        """A random batch. ``balance="none"``: every sample equally likely; ``"stage"``: every
        stage (instruction) equally likely, its samples uniformly within it, so a short contact
        stage (a needle pick: 11 frames an episode against the reach's 56) is drawn as often as
        the long ones."""
        if balance == "none":
            index = torch.randint(self.size, (batch_size,), generator=generator)
        elif balance == "stage":
            index = torch.multinomial(self._stage_weights(), batch_size, replacement=True, generator=generator)
        else:
            raise ValueError(f"balance must be one of {BALANCE_MODES}, got {balance!r}.")
        return self.with_text(self.buffer[index])

    def _stage_weights(self) -> torch.Tensor:
        if getattr(self, "_weights", None) is None:
            ids = self.buffer[:][keys.INSTRUCTION_ID].reshape(-1)
            self._weights = 1.0 / torch.bincount(ids, minlength=len(self.instructions)).double()[ids]
        return self._weights

    def stage_counts(self) -> dict[str, int]:
        """Samples per instruction (stage)."""
        ids = self.buffer[:][keys.INSTRUCTION_ID].reshape(-1)
        return dict(zip(self.instructions, torch.bincount(ids, minlength=len(self.instructions)).tolist()))

    def batches(self, batch_size: int):
        """The whole dataset in order, in batches (validation)."""
        for start in range(0, self.size, batch_size):
            yield self.with_text(self.buffer[torch.arange(start, min(start + batch_size, self.size))])


#: how :meth:`EpisodeDataset.sample` draws a batch (``balance=``; train's ``balance``)
BALANCE_MODES = ("none", "stage")


def _tracked_layout(episodes) -> tuple[int, tuple | None]:
    """D of the episodes' tracked state (the same in every one, or an error naming the odd one)
    and its layout as the files record it (``meta["tracked_layout"]``), if they do."""
    dim, layout, first = None, None, None
    for name, ep in episodes:
        d = ep.get(keys.TRACKED).shape[-1]
        meta = ep.get_non_tensor("meta") if "meta" in ep.keys() else None
        recorded = meta.get("tracked_layout") if isinstance(meta, dict) else None
        recorded = tuple((str(n), int(k)) for n, k in json.loads(recorded)) if recorded else None
        if dim is None:
            dim, layout, first = d, recorded, name
        elif d != dim or (recorded is not None and layout is not None and recorded != layout):
            raise ValueError(
                f"{name}: its tracked state ({d} floats, layout {recorded}) differs from {first}'s ({dim}, {layout}): "
                f"pool episodes of one suite per dataset."
            )
        layout = layout or recorded
    return dim, layout
