"""Localization pretraining of the image policy's conv stem: ``python -m tdhd_rl.pretrain``.

Two resumable stages (docs/policy.md, "Localization pretraining"):

1. **Frames** (:mod:`tdhd_rl.data.frames`): scripted-expert episodes of each task of the suite,
   each a new object placement, rendered at random steps only, written in shards under
   ``frames_dir``; shards on disk are kept. With ``takeover.checkpoint`` a learned policy drives
   each episode's first steps (frames of its own states); ``steps=0`` stops here (frames for
   ``train``'s ``localization_frames``).
2. **Stem**: the policy group's conv stem (its spatial-softmax keypoints) and localization head
   trained on those frames alone with the localization loss the policy trains with
   (:func:`~tdhd_rl.modules.localization.localization_loss`), AdamW, cosine schedule; the
   held-out shards' median error [mm] of each view's estimate of the suite's first tracked point
   (and of its other object-frame points, ``.../<point>/<camera>``) is logged every
   ``eval_every`` steps, over all of them and per task (``.../<task>/<camera>``: the reach's
   frames, the object not yet held, are where the views alone must locate it).
   ``out_dir/stem.pt`` (:func:`~tdhd_rl.modules.localization.save_stem`) starts a policy: ``python -m tdhd_rl.train policy=<the same group> init_stem=<out_dir>/stem.pt``.

The head reads each view's keypoints and the proprioception normalized with the frames' own
statistics; the policy normalizes it with its demonstrations' (the same experts' states), and
its training goes on with the localization loss, so the head adapts to the difference.
"""
from __future__ import annotations

import itertools
import json
import logging
import math
import multiprocessing as mp
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig
from torchrl.record.loggers import CSVLogger
from tqdm import tqdm

from tdhd_rl import keys
from tdhd_rl._io import atomic_path, write_text_atomic
from tdhd_rl.config_schema import PretrainConfig, checked
from tdhd_rl.data.frames import frame_shard_path, is_complete_shard, load_frames, render_shard, shard_split
from tdhd_rl.modules import PolicyConfig, compute_stats
from tdhd_rl.modules.localization import LocalizationHead, localization_errors, localization_loss, save_stem
from tdhd_rl.modules.normalization import Normalizer
from tdhd_rl.modules.prefix_encoder import ConvStem
from tdhd_rl.train import random_shift

log = logging.getLogger(__name__)
CHECKPOINT = "pretrain_checkpoint.pt"
STEM = "stem.pt"
MANIFEST = "frames.json"
#: the frame settings a re-run must share with the shards on disk (they set seeds and splits)
_FRAME_KEYS = ("suite", "episodes_per_task", "episodes_per_shard", "render_probability", "train_fraction", "seed", "image_size",
               "takeover")


def validate(cfg) -> dict:
    """The config checked (types and ranges: :class:`~tdhd_rl.config_schema.PretrainConfig`; the
    suite's tasks and the policy group here), as a plain dict."""
    from tdhd_rl.envs.tasks import resolve_tasks

    cfg = checked(PretrainConfig, cfg)
    cfg["tasks"] = resolve_tasks(cfg["suite"], cfg["tasks"])
    policy = {k: v for k, v in dict(cfg["policy"] or {}).items() if k != "_target_"}
    if not float(policy.get("localization_weight") or 0) > 0:
        raise ValueError(f"pretrain trains the conv stem's keypoints and the localization head; the policy group has "
                         f"localization_weight={policy.get('localization_weight')!r}: use one with a head (policy=pi0_localize).")
    cfg["policy"] = policy
    cfg["image_size"] = [int(v) for v in policy.get("image_size", (64, 64))]
    if cfg["takeover"]["checkpoint"] is not None:
        from tdhd_rl.collect import resolve_takeover

        theirs = [int(v) for v in resolve_takeover(cfg["takeover"], cfg["tasks"]).image_size]
        if "image" in cfg["takeover"]["observation"] and theirs != cfg["image_size"]:
            raise ValueError(f"takeover.checkpoint {cfg['takeover']['checkpoint']} reads {theirs} views; the frames are rendered at "
                             f"policy.image_size={cfg['image_size']}: pretrain with the policy group it was trained with.")
    else:
        cfg["takeover"] = None  # expert-only frames (their manifest: the other fields mean nothing)
    cfg["shards_per_task"] = shards = cfg["episodes_per_task"] // cfg["episodes_per_shard"]
    if round(cfg["train_fraction"] * shards) in (0, shards):
        raise ValueError(f"episodes_per_task={cfg['episodes_per_task']} makes {shards} shard(s) per task, of which "
                         f"train_fraction={cfg['train_fraction']} leaves none to train or none held out: render more "
                         f"shards (episodes_per_task / episodes_per_shard) or change train_fraction.")
    return cfg


def _check_manifest(cfg) -> None:
    """The shards on disk were made with the settings of this run (else their seeds and splits differ)."""
    manifest = Path(cfg["frames_dir"]) / MANIFEST
    mine = {k: cfg[k] for k in _FRAME_KEYS}
    if manifest.exists():
        before = json.loads(manifest.read_text())
        differ = {k: (mine[k], before.get(k)) for k in _FRAME_KEYS if before.get(k) != mine[k]}
        if differ:
            raise ValueError(f"pretrain: the frames in {cfg['frames_dir']} were rendered with other settings; (this run, "
                             f"{manifest}): {differ}. Use a new frames_dir, or the settings they were made with.")
    else:
        write_text_atomic(manifest, json.dumps(mine, indent=2))


def plan(cfg) -> list[tuple]:
    """The shards still to render (missing or unreadable); removes a crashed run's strays."""
    _check_manifest(cfg)
    jobs = []
    for task_index, task in enumerate(cfg["tasks"]):
        folder = Path(cfg["frames_dir"]) / task
        if folder.exists():
            for stray in folder.glob(".shard_*.tmp"):
                stray.unlink()
        for shard in range(cfg["shards_per_task"]):
            if not is_complete_shard(frame_shard_path(cfg["frames_dir"], task, shard)):
                jobs.append((cfg, task_index, task, shard))
    return jobs


def render(cfg) -> int:
    """Render the missing shards (``workers`` processes, a progress bar); the number rendered now."""
    jobs = plan(cfg)
    if not jobs:
        return 0
    workers = min(cfg["workers"], len(jobs))
    bar = tqdm(total=len(jobs), desc=f"rendering frames into {cfg['frames_dir']}", unit="shard")
    if workers == 1:
        for job in jobs:
            render_shard(job)
            bar.update()
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            for _ in pool.imap_unordered(render_shard, jobs):
                bar.update()
    bar.close()
    return len(jobs)


def shard_files(cfg, split: str, tasks=None) -> list[Path]:
    """The shards of ``split`` of ``tasks`` (default: the run's), task by task."""
    return [frame_shard_path(cfg["frames_dir"], task, i) for task in (cfg["tasks"] if tasks is None else tasks)
            for i in range(cfg["shards_per_task"]) if shard_split(i, cfg["shards_per_task"], cfg["train_fraction"]) == split]


class Pretrainer:
    """The pretraining run of one ``out_dir`` (its frames rendered first); ``run()`` trains to ``steps``."""

    def __init__(self, cfg):
        cfg = validate(cfg)
        self.cfg = cfg
        self.out = Path(cfg["out_dir"])
        self.out.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(int(cfg["threads"]))
        rendered = render(cfg)
        if rendered:
            log.info("rendered %d shards into %s", rendered, cfg["frames_dir"])
        self.train_set, layout = load_frames(shard_files(cfg, "train"))
        # the held-out frames task by task (the reach's frames, the object on the table, are where
        # a view alone must locate it; after a grasp the proprioception places it too)
        parts = [load_frames(shard_files(cfg, "val", [task]))[0] for task in cfg["tasks"]]
        self.val_set = torch.cat(parts)
        ends = list(itertools.accumulate(part.shape[0] for part in parts))
        self.val_tasks = {task: (end - part.shape[0], end) for task, part, end in zip(cfg["tasks"], parts, ends)}  #: task -> its rows
        from tdhd_rl.envs.tasks import SUITES

        expected = tuple(tuple(e) for e in SUITES[cfg["suite"]].tracked_layout)
        if layout != expected:
            raise ValueError(f"the frames in {cfg['frames_dir']} have the tracked layout {layout}; suite={cfg['suite']} has {expected}.")
        self.layout = layout
        # the other points an arm's targets are relative to (Suite.object_frame: the tissue's cut target)
        self.frame_points = tuple(dict.fromkeys(p for _, p in SUITES[cfg["suite"]].object_frame if p != layout[0][0]))
        labels = self.train_set.get(keys.OBJECT_LABELS)
        self.config = config = PolicyConfig(**{**cfg["policy"], "localization_dim": int(labels.shape[-1])})
        torch.manual_seed(cfg["seed"])
        self.stem = ConvStem.from_config(config)
        self.head = LocalizationHead(len(config.cameras), config.keypoints_per_view, config.state_dim, config.localization_dim,
                                     config.localization_hidden, Normalizer(config.localization_dim, config.normalization,
                                                                            compute_stats(labels.float())))
        self.state_norm = Normalizer(config.state_dim, config.normalization, compute_stats(self.train_set.get(keys.STATE).float()))
        # the stem's token projections are not trained here (the policy trains them)
        self.params = [p for name, p in self.stem.named_parameters() if not name.startswith(("proj.", "kp_proj.", "kp_embed"))]
        self.params += list(self.head.parameters())
        self.optim = torch.optim.AdamW(self.params, lr=cfg["lr"], weight_decay=cfg["weight_decay"])
        self.data_gen = torch.Generator().manual_seed(cfg["seed"])
        self.step = 0
        if cfg["resume"] and (self.out / CHECKPOINT).exists():
            self._load()
        self.logger = CSVLogger(exp_name="pretrain", log_dir=str(self.out))

    # -- checkpoints --------------------------------------------------------------------------
    def _load(self) -> None:
        state = torch.load(self.out / CHECKPOINT, map_location="cpu", weights_only=True)
        if PolicyConfig(**state["config"]).to_dict() != self.config.to_dict():  # (a file's defaults filled in)
            raise ValueError(f"out_dir={self.out} holds a pretraining run of another policy config; set out_dir to a new "
                             f"folder (or resume=false to start over there).")
        self.stem.load_state_dict(state["stem"])
        self.head.load_state_dict(state["head"])
        self.optim.load_state_dict(state["optim"])
        self.data_gen.set_state(state["data_gen"])
        self.step = int(state["step"])
        log.info("resumed %s at step %d", self.out, self.step)

    def save(self, metrics: dict) -> None:
        with atomic_path(self.out / CHECKPOINT, suffix=".tmp") as tmp:
            torch.save({"stem": self.stem.state_dict(), "head": self.head.state_dict(), "optim": self.optim.state_dict(),
                        "data_gen": self.data_gen.get_state(), "step": self.step, "config": self.config.to_dict()}, tmp)
        save_stem(self.out / STEM, self.stem, self.head, self.config, step=self.step, suite=self.cfg["suite"],
                  metrics={k: float(v) for k, v in metrics.items()})

    # -- loop ---------------------------------------------------------------------------------
    def _lr(self) -> float:
        cfg = self.cfg
        warm = min(1.0, (self.step + 1) / max(1, cfg["warmup_steps"]))
        return cfg["lr"] * warm * 0.5 * (1 + math.cos(math.pi * min(1.0, self.step / cfg["steps"])))

    def predict(self, batch, *, augment: bool = False) -> torch.Tensor:
        """Each view's estimate ``[B, V, D]`` (normalized) of the batch's object labels."""
        views = []
        for cam in self.config.cameras:
            image = batch.get(keys.camera_key(cam))
            shifted = self.cfg["augment_cameras"]
            if augment and self.cfg["augment_shift"] and (shifted is None or cam in shifted):
                image = random_shift(image, self.cfg["augment_shift"], self.data_gen)
            views.append(image)
        images = torch.stack(views, dim=1)  # [B, V, 3, H, W]
        _, points = self.stem.encode(images.flatten(0, 1))
        state = batch.get(keys.STATE).float()
        if augment:
            state = self.state_norm.jitter(state, self.cfg.get("augment_state_noise", 0.0), self.data_gen)
        return self.head(points.unflatten(0, images.shape[:2]), self.state_norm.normalize(state))

    @torch.no_grad()
    def validation(self) -> dict:
        """``val_localization_mm/<camera>`` (median) and ``val_localization_p90_mm/<camera>`` of
        each view's error on the suite's first tracked point, over the held-out frames, and the
        same per task (``val_localization_mm/<task>/<camera>``, ...); for each other point of the
        suite's object frame (the tissue's cut target) ``val_localization_mm/<point>/<camera>``
        and its p90, over every held-out frame and per task (``.../<point>/<task>/<camera>``)."""
        names = (self.layout[0][0], *self.frame_points)
        errors = {name: [] for name in names}  # (GroupNorm, no dropout: training and evaluation modes compute alike)
        for start in range(0, self.val_set.shape[0], 256):
            batch = self.val_set[start:start + 256]
            found = localization_errors(self.head, self.predict(batch), batch.get(keys.OBJECT_LABELS), self.layout)
            for name in names:
                errors[name].append(found[name])
        metrics = {}
        for name in names:
            err = torch.cat(errors[name]) * 1000.0  # [N, V] mm
            prefix = "" if name == self.layout[0][0] else f"{name}/"
            for v, cam in enumerate(self.config.cameras):
                metrics[f"val_localization_mm/{prefix}{cam}"] = float(err[:, v].median())
                metrics[f"val_localization_p90_mm/{prefix}{cam}"] = float(err[:, v].quantile(0.9))
                for task, (start, end) in self.val_tasks.items():
                    metrics[f"val_localization_mm/{prefix}{task}/{cam}"] = float(err[start:end, v].median())
                    metrics[f"val_localization_p90_mm/{prefix}{task}/{cam}"] = float(err[start:end, v].quantile(0.9))
        return metrics

    def run(self, until: int | None = None) -> dict:
        """Train to ``cfg["steps"]`` (or stop early at step ``until``, as an interruption would)."""
        cfg = self.cfg
        stop = cfg["steps"] if until is None else min(until, cfg["steps"])
        bar = tqdm(total=cfg["steps"], initial=self.step, desc=f"pretraining {self.out}", unit="step")
        last: dict = {}
        n = self.train_set.shape[0]
        while self.step < stop:
            for group in self.optim.param_groups:
                group["lr"] = self._lr()
            batch = self.train_set[torch.randint(0, n, (cfg["batch_size"],), generator=self.data_gen)]
            loss = localization_loss(self.head, self.predict(batch, augment=True), batch.get(keys.OBJECT_LABELS))
            self.optim.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.params, 1.0)
            self.optim.step()
            self.step += 1
            bar.update()
            last["loss"] = loss.item()
            if self.step % cfg["log_every"] == 0 or self.step == cfg["steps"]:
                self.logger.log_scalar("loss", last["loss"], step=self.step)
                bar.set_postfix(loss=f"{last['loss']:.4f}")
            if self.step % cfg["eval_every"] == 0 or self.step == stop:
                metrics = self.validation()
                for name, value in metrics.items():
                    self.logger.log_scalar(name, value, step=self.step)
                last.update(metrics)
                self.save(metrics)
                pooled = [metrics[f"val_localization_mm/{cam}"] for cam in self.config.cameras]
                bar.set_postfix(loss=f"{last['loss']:.4f}", val_mm=f"{min(pooled):.2f}")
        bar.close()
        if not last:  # nothing left to train (a finished run re-run): its held-out errors as they are
            last.update(self.validation())
        return {"step": self.step, **last}


def run(cfg) -> dict:
    """Render the missing frames, then pretrain to ``steps`` (``steps=0``: render only)."""
    settings = validate(cfg)
    if settings["steps"] == 0:
        return {"step": 0, "shards_rendered": render(settings)}
    return Pretrainer(cfg).run()


@hydra.main(version_base="1.3", config_path="../conf", config_name="pretrain")
def main(cfg: DictConfig) -> None:
    result = run(cfg)
    if "shards_rendered" in result:
        print(f"steps=0: {result['shards_rendered']} frame shard(s) rendered into {cfg.frames_dir}, nothing trained")
        return
    print(f"pretrained to step {result['step']}: " + ", ".join(f"{k}={v:.4g}" for k, v in result.items() if k != "step"))


if __name__ == "__main__":
    main()
