"""Episodes as ALOHA-compatible HDF5 files, one per episode, written atomically.

Layout (``T`` steps; observation ``t`` precedes action ``t``, as in ALOHA's recorder):

```
/observations/images/<cam>   (T, H, W, 3) uint8, chunked per frame, gzip (not in a state-only file)
/observations/qpos           (T, 14) float32: left 6 joints, left jaw, right 6 joints, right jaw
/observations/depth/exterior (T, H, W) float32 [m]          -- extras of this project below
/observations/tracked        (T, D) float32: the tracker's report (the suite's tracked_layout; state modes)
/observations/tracked_valid  (T,) bool: whether the tracker's last refresh reported
/labels/objects              (T, D) float32: where the objects are, noise-free, in the tracked layout
                             (the simulator's ground truth for localization supervision; sim only)
/observations/state          (T, 28) float32 (tdhd_rl.envs.STATE_LAYOUT)
/observations/tcp_pose       (T, 12) float32
/observations/instrument     (T, 4) float32: the four instrument motor readings
/observations/stage          (T,) int64
/action                      (T, 14) float32 (tdhd_rl.envs.ACTION_LAYOUT): the expert's action
/applied_action              (T, 14) float32: what the env executed, when it differs (perturb.rate > 0)
/timestamps                  (T,) float64 [s], 30 Hz (host monotonic times on the robot)
/hardware/...                recorded on the robot: applied_joints (T,12), applied_instrument (T,4),
                             clamp/<flag> (T,2) bool, state_age, camera_skew, host_time (tdhd_rl.envs.hardware)
/success/<stage>             (T,) bool: the stage's predicate after action t
/language_instruction        (T,) utf-8 strings
attrs: sim, task, suite, seed, split, episode, fps, instruction, stages, format,
       observation ("image", "state" or "image+state": what the file holds), and with the
       tracked state tracked_layout (JSON [[name, size], ...]), tracker_sigma/_dropout/_latency
```

A file written before the tracked state was stored has no ``observation`` attribute: it holds
images only (``"image"``).
"""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict

from tdhd_rl import keys
from tdhd_rl._io import atomic_path

__all__ = [
    "FORMAT", "CorruptEpisodeError", "episode_from_rollout", "episode_observation", "episode_split", "read_episode",
    "write_episode", "is_complete",
]

FORMAT = "tdhd_rl.episode/1"


class CorruptEpisodeError(ValueError):
    """An episode file that cannot be read (truncated, corrupt, or not this format).

    Its message names the file, says what is wrong and how to go on: re-collect it (a
    collection resumes and re-records the episodes whose file is missing or unreadable) or move
    it out of the folder to train without it."""

    @classmethod
    def of(cls, path: Path, problem: str) -> CorruptEpisodeError:
        return cls(
            f"{path}: {problem}. Delete it and re-run the collection that wrote it (python -m tdhd_rl.collect "
            f"with the same out_dir re-records missing and unreadable episodes), or move it out of "
            f"{path.parent} to go on without it."
        )


_LABELS_PATH = "/".join(keys.OBJECT_LABELS)  #: the object labels' dataset in a file: /labels/objects


def _qpos(joint_pos: np.ndarray, instrument: np.ndarray) -> np.ndarray:
    """ALOHA's qpos: 6 left joints, left gripper, 6 right joints, right gripper."""
    left_jaw = instrument[:, 0:2].mean(-1, keepdims=True)
    right_jaw = instrument[:, 2:4].mean(-1, keepdims=True)
    return np.concatenate([joint_pos[:, :6], left_jaw, joint_pos[:, 6:], right_jaw], axis=-1).astype(np.float32)


def episode_from_rollout(rollout: TensorDict, stages: tuple[str, ...]) -> dict:
    """Arrays of one env rollout ``[T]`` (observation t with action t), ready for writing."""
    obs = rollout[keys.OBSERVATION]
    joint_pos = obs["joint_pos"].numpy()
    instrument = obs["instrument"].numpy()
    texts = rollout[keys.INSTRUCTION]
    # a perturbed expert (tdhd_rl.envs.PerturbedExpert) keeps its own action as the label
    applied = rollout[keys.ACTION]
    label = rollout.get(keys.EXPERT_ACTION, applied)
    texts = [texts] * rollout.shape[0] if isinstance(texts, str) else list(texts)
    # what the env's observation mode carried: the views, the tracked state, or both
    images = "image" in obs.keys()
    tracked = keys.TRACKED[1] in obs.keys()
    truth = rollout.get((keys.PRIVILEGED, "tracked"), None)
    return {
        "images": {cam: obs["image", cam].permute(0, 2, 3, 1).contiguous().numpy() for cam in keys.CAMERAS} if images else None,
        "depth": obs["depth", keys.EXTERIOR][:, 0].numpy().astype(np.float32) if images else None,
        "tracked": obs[keys.TRACKED[1]].numpy().astype(np.float32) if tracked else None,
        "tracked_valid": obs[keys.TRACKED_VALID[1]].reshape(-1).numpy().astype(bool) if tracked else None,
        # the privileged env's noise-free tracked state (state modes; a collection always has one)
        "labels": None if truth is None else truth.numpy().astype(np.float32),
        "qpos": _qpos(joint_pos, instrument),
        "state": obs["state"].numpy().astype(np.float32),
        "tcp_pose": obs["tcp_pose"].numpy().astype(np.float32),
        "instrument": instrument.astype(np.float32),
        "stage": obs["stage"].numpy().astype(np.int64),
        "action": label.numpy().astype(np.float32),
        "applied_action": None if label is applied else applied.numpy().astype(np.float32),
        "success": {s: rollout["next", keys.SUCCESS, s].reshape(-1).numpy().astype(bool) for s in stages},
        "language_instruction": texts,
    }


def write_episode(path: str | Path, episode: dict, *, attrs: dict, fps: float = 30.0) -> Path:
    """Write one episode atomically: a temporary file in the same folder, then a rename, so a
    crash never leaves a partial file under the final name. The ``observation`` attribute says
    what it holds: the views (``episode["images"]``), the tracked state (``episode["tracked"]``)
    or both."""
    path = Path(path)
    has_images = episode.get("images") is not None
    has_tracked = episode.get("tracked") is not None
    if not (has_images or has_tracked):
        raise ValueError(f"write_episode({path}): the episode has neither images nor a tracked state.")
    observation = "image+state" if has_images and has_tracked else "image" if has_images else "state"
    # ".<stem>.*.tmp": the strays a resumed collection removes (tdhd_rl.collect.plan)
    with atomic_path(path, prefix=f".{path.stem}.", suffix=".tmp") as tmp, h5py.File(tmp, "w") as f:
        T = len(episode["action"])
        obs = f.create_group("observations")
        if has_images:
            images = obs.create_group("images")
            for cam, frames in episode["images"].items():
                images.create_dataset(cam, data=frames, chunks=(1, *frames.shape[1:]), compression="gzip", compression_opts=4)
            obs.create_dataset("depth/exterior", data=episode["depth"], chunks=(1, *episode["depth"].shape[1:]), compression="gzip", compression_opts=4)
        if has_tracked:
            obs.create_dataset("tracked", data=np.asarray(episode["tracked"], dtype=np.float32))
            obs.create_dataset("tracked_valid", data=np.asarray(episode["tracked_valid"], dtype=bool).reshape(T))
        for name in ("qpos", "state", "tcp_pose", "instrument", "stage"):
            obs.create_dataset(name, data=episode[name])
        if episode.get("labels") is not None:
            f.create_dataset(_LABELS_PATH, data=np.asarray(episode["labels"], dtype=np.float32))
        f.create_dataset("action", data=episode["action"])
        if episode.get("applied_action") is not None:
            f.create_dataset("applied_action", data=episode["applied_action"])
        stamps = episode.get("timestamps")
        f.create_dataset("timestamps", data=np.arange(T, dtype=np.float64) / fps if stamps is None else np.asarray(stamps, dtype=np.float64))
        for name, data in (episode.get("extras") or {}).items():  # e.g. the hardware env's diagnostics
            f.create_dataset(name, data=np.asarray(data))
        for stage, flags in episode["success"].items():
            f.create_dataset(f"success/{stage}", data=flags)
        f.create_dataset("language_instruction", data=episode["language_instruction"], dtype=h5py.string_dtype("utf-8"))
        for k, v in {"sim": True, **attrs, "fps": fps, "format": FORMAT, "observation": observation}.items():
            f.attrs[k] = v
    return path


def is_complete(path: str | Path) -> bool:
    """Whether ``path`` is a readable episode file of this format (resuming skips those)."""
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("format") == FORMAT and "action" in f
    except (OSError, KeyError):
        return False


def _attribute(value):
    """An HDF5 attribute as Python: a scalar (or a one-element array) as its item, a longer
    array (a whole-suite episode's ``stages``) as a list of items."""
    if isinstance(value, np.ndarray) and value.size != 1:
        return [v.decode() if isinstance(v, bytes) else v for v in value.tolist()]
    return value.item() if hasattr(value, "item") else value


def read_episode(path: str | Path, *, images: bool = True) -> TensorDict:
    """One episode as a TensorDict ``[T]`` in torchrl's canonical VLA layout (uint8 C x H x W
    images, where the file has them and ``images``; the tracked state at ``keys.TRACKED`` /
    ``keys.TRACKED_VALID`` where it has it), with ``("next", "done")`` True at the last step and
    the file's attributes under ``"meta"`` (non-tensor; ``meta["observation"]`` says what the
    file holds). Raises :class:`CorruptEpisodeError` naming the file."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT:
                raise CorruptEpisodeError.of(path, f"not a tdhd_rl episode (format {f.attrs.get('format')!r})")
            obs = f["observations"]
            T = f["action"].shape[0]
            td = TensorDict(batch_size=[T])
            if images and "images" in obs:
                for cam in obs["images"]:
                    td[keys.camera_key(cam)] = torch.from_numpy(obs["images"][cam][()]).permute(0, 3, 1, 2).contiguous()
                td[keys.depth_key(keys.EXTERIOR)] = torch.from_numpy(obs["depth/exterior"][()]).unsqueeze(1)
            if "tracked" in obs:
                td[keys.TRACKED] = torch.from_numpy(obs["tracked"][()])
                td[keys.TRACKED_VALID] = torch.from_numpy(obs["tracked_valid"][()]).unsqueeze(-1)
            labels = f.get(_LABELS_PATH)
            if labels is not None:
                td[keys.OBJECT_LABELS] = torch.from_numpy(labels[()])
            for name, key in (("state", keys.STATE), ("tcp_pose", keys.TCP_POSE), ("instrument", keys.INSTRUMENT), ("stage", keys.STAGE)):
                td[key] = torch.from_numpy(obs[name][()])
            td[(keys.OBSERVATION, "qpos")] = torch.from_numpy(obs["qpos"][()])
            td[keys.ACTION] = torch.from_numpy(f["action"][()])
            if "applied_action" in f:
                td["applied_action"] = torch.from_numpy(f["applied_action"][()])
            td["timestamps"] = torch.from_numpy(f["timestamps"][()])
            for stage in f["success"]:
                td[("next", keys.SUCCESS, stage)] = torch.from_numpy(f["success"][stage][()]).unsqueeze(-1)
            done = torch.zeros(T, 1, dtype=torch.bool)
            done[-1] = True
            td[("next", keys.DONE)] = done
            td[keys.INSTRUCTION] = NonTensorStack(*[s.decode() if isinstance(s, bytes) else s for s in f["language_instruction"][()]])
            meta = {k: _attribute(v) for k, v in f.attrs.items()}
            meta.setdefault("observation", "image")  # written before the tracked state was stored
    except CorruptEpisodeError:
        raise
    except (OSError, KeyError, ValueError) as err:
        raise CorruptEpisodeError.of(path, f"corrupt or truncated episode file ({err})") from None
    td.set_non_tensor("meta", meta)
    return td


def episode_observation(path: str | Path) -> str:
    """What an episode file holds: ``"image"``, ``"state"`` or ``"image+state"`` (its
    ``observation`` attribute; ``"image"`` for a file written before it existed). Raises
    :class:`CorruptEpisodeError` naming the file when it cannot be opened."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            value = f.attrs.get("observation", "image")
    except OSError as err:
        raise CorruptEpisodeError.of(path, f"corrupt or truncated episode file ({err})") from None
    return value.decode() if isinstance(value, bytes) else str(value)


def episode_split(path: str | Path) -> str | None:
    """The ``split`` attribute of an episode file ("train", "test"). Raises
    :class:`CorruptEpisodeError` naming the file when it cannot be opened."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            split = f.attrs.get("split")
    except OSError as err:
        raise CorruptEpisodeError.of(path, f"corrupt or truncated episode file ({err})") from None
    return split.decode() if isinstance(split, bytes) else split
