"""Offline behaviour cloning of the flow-matching policy: ``python -m tdhd_rl.train``.

Reads the train split of the HDF5 demonstrations, computes normalization statistics once (they
go into the checkpoint; of the tracked object state too with ``policy.observation=state`` or
``image+state``, whose ``tracked_dim`` comes from the data), trains with AdamW and an EMA of the
weights, reports a validation loss on the test split, logs with torchrl's CSV logger, writes atomic checkpoints, and resumes the
same run (same data order, same noise) from its last checkpoint. ``device=cuda`` puts the
policy, the loss and each batch on the GPU; the replay buffer is sampled and augmented on the
CPU, and the noise is drawn there too (CPU generators), so the checkpoints hold CPU tensors and
a run resumes on either device.
"""
from __future__ import annotations

import copy
import logging
import math
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.record.loggers import CSVLogger
from tqdm import tqdm

from tdhd_rl import keys
from tdhd_rl._io import atomic_path, on_cpu
from tdhd_rl.config_schema import TrainConfig, checked
from tdhd_rl.data.dataset import EpisodeDataset, episode_files
from tdhd_rl.data.frames import POLICY_DRIVING, frame_shards, load_frames
from tdhd_rl.language import InstructionTokenizer
from tdhd_rl.modules.localization import load_stem, localization_errors, localization_loss
from tdhd_rl.modules.policy import PADDING_MODES, make_loss
from tdhd_rl.modules import ActionFrame, PolicyConfig, compute_stats, make_policy, save_policy
from tdhd_rl.observation import check_observation_mode

log = logging.getLogger(__name__)
CHECKPOINT = "checkpoint.pt"
POLICY = "policy.pt"


def validate(cfg) -> dict:
    """The config checked (types and ranges: :class:`~tdhd_rl.config_schema.TrainConfig`; the
    suite's tasks and the logger's package here), as a plain dict."""
    from tdhd_rl.envs.tasks import resolve_tasks

    cfg = checked(TrainConfig, cfg)
    cfg["tasks"] = resolve_tasks(cfg["suite"], cfg["tasks"])
    if cfg["init_from"] and cfg["resume"] and (Path(cfg["out_dir"]) / CHECKPOINT).exists():
        log.info("resuming the run in %s: its checkpoint replaces init_from's weights", cfg["out_dir"])
    if cfg["logger"] == "tensorboard":
        import importlib.util

        if importlib.util.find_spec("tensorboard") is None:
            raise ImportError("logger=tensorboard needs the tensorboard package (pip install tensorboard); "
                              "logger=csv needs nothing.")
    return cfg


def make_logger(kind: str, out: Path):
    """torchrl's CSV logger (default) or its TensorBoard logger, writing under ``out/train``."""
    if kind == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name="train", log_dir=str(out))
    return CSVLogger(exp_name="train", log_dir=str(out))


def _save_atomic(obj, path: Path) -> None:
    with atomic_path(path, suffix=".tmp") as tmp:
        torch.save(obj, tmp)


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """Random-shift augmentation of uint8 images ``[B, C, H, W]``: pad every side by ``pad``
    pixels (edge replicated) and crop back at a random offset per image (DrQ; the random crop
    of Diffusion Policy), offsets drawn from ``generator``."""
    if pad == 0:
        return images
    b, _, h, w = images.shape
    padded = torch.nn.functional.pad(images.float(), (pad, pad, pad, pad), mode="replicate")
    dy, dx = torch.randint(0, 2 * pad + 1, (2, b), generator=generator)
    rows = (torch.arange(h)[None] + dy[:, None])[:, :, None]  # [B, H, 1]
    cols = (torch.arange(w)[None] + dx[:, None])[:, None, :]  # [B, 1, W]
    out = padded.permute(0, 2, 3, 1)[torch.arange(b)[:, None, None], rows, cols]  # [B, H, W, C]
    return out.permute(0, 3, 1, 2).to(images.dtype)


class Trainer:
    """The training run of one ``out_dir``; ``run()`` trains until ``steps`` (resuming if asked)."""

    def __init__(self, cfg):
        cfg = validate(cfg)
        self.cfg = cfg
        self.out = Path(cfg["out_dir"])
        self.out.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(int(cfg["threads"]))
        self.device = torch.device(cfg["device"])
        policy_cfg = dict(cfg["policy"])
        horizon = int(policy_cfg.get("horizon", 50))
        # the datasets read what the policy's observation mode needs (no views for "state"); an
        # episode without it is an error naming the file and the entry
        mode = check_observation_mode(policy_cfg.get("observation", "image"), name="policy.observation")
        self.train_set = EpisodeDataset(episode_files(cfg["data_dir"], cfg["tasks"], "train"), horizon, observation=mode,
                                        storage=cfg["storage"], stride=cfg["stride"])
        test_files = episode_files(cfg["data_dir"], cfg["tasks"], "test")
        self.test_set = EpisodeDataset(test_files, horizon, observation=mode, stride=cfg["stride"]) if test_files else None
        texts = self.train_set.instructions + (self.test_set.instructions if self.test_set else [])
        policy_cfg = {k: v for k, v in policy_cfg.items() if k != "_target_"}
        tracked = self._check_observation(policy_cfg)
        if tracked is not None:
            policy_cfg["tracked_dim"] = tracked.shape[-1]
        self._resolve_object_frame(policy_cfg)
        self._resolve_localization(policy_cfg)
        if policy_cfg.get("stage_stats") and not policy_cfg.get("stats_instructions"):
            from tdhd_rl.envs.tasks import SUITES

            suite = SUITES[cfg["suite"]]
            policy_cfg["stats_instructions"] = [suite.instructions[stage] for stage in suite.stages]
        config = PolicyConfig(**policy_cfg)
        if cfg.get("init_from"):
            # fine-tuning: weights, statistics and vocabulary of a trained policy
            self.policy = _init_from(cfg["init_from"], config)
            unknown = sorted({w for t in texts for w in self.policy.tokenizer.split(t)} - set(self.policy.tokenizer.words))
            if unknown:
                raise ValueError(f"init_from={cfg['init_from']}: its vocabulary lacks the words {unknown} of these instructions.")
        else:
            frame = ActionFrame(config.delta_action_dims, config.delta_state_dims, config.delta_reference)
            # absolute actions: the statistics of every action; delta actions: of every valid chunk
            # step relative to its sample's state (what the policy is trained to output)
            if config.stage_stats:
                action_stats = self._stage_stats(frame, config)
            else:
                action_stats = compute_stats(self.train_set.actions() if frame.is_absolute else self.train_set.delta_targets(frame))
            self.policy = make_policy(
                config,
                action_stats=action_stats,
                state_stats=compute_stats(self.train_set.states()),
                tracked_stats=None if tracked is None else compute_stats(tracked),
                relative_stats=None if not config.relative_tracked else compute_stats(
                    tracked[:, list(config.relative_tracked_dims)]
                    - self.train_set.states()[:, list(config.relative_state_dims)].float()),
                label_stats=compute_stats(self.train_set.object_labels().float()) if config.localization else None,
                tokenizer=InstructionTokenizer(texts),
                seed=cfg["seed"],
            )
            if cfg.get("init_stem"):
                # localization pretraining (python -m tdhd_rl.pretrain): the stem and the head start from it
                pretrained = load_stem(self.policy.encoder, cfg["init_stem"])
                log.info("init_stem=%s: the conv stem and localization head of pretraining step %s (held-out %s)",
                         cfg["init_stem"], pretrained.get("step"), pretrained.get("metrics"))
        self.frames, self.val_frames = self._localization_frames(config)
        self.policy.to(self.device)
        self.ema = copy.deepcopy(self.policy).requires_grad_(False)
        self.optim = torch.optim.AdamW(self.policy.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
        self.data_gen = torch.Generator().manual_seed(cfg["seed"])
        self.loss = make_loss(self.policy, padding=cfg.get("padding", "mask"), generator=torch.Generator().manual_seed(cfg["seed"] + 1),
                              state_noise=cfg.get("augment_state_noise", 0.0))
        self.step = 0
        if cfg["resume"] and (self.out / CHECKPOINT).exists():
            self._load()
        self.logger = make_logger(cfg.get("logger", "csv"), self.out)

    def _stage_stats(self, frame, config: PolicyConfig) -> dict:
        """Per-stage action statistics ``[stages, A]``: of every valid chunk step of the samples
        whose instruction is the stage's (relative to the frame's reference). A stage without
        samples (``tasks=`` left it out) gets the statistics of all the others, and says so."""
        targets, ids = self.train_set.delta_targets(frame, instructions=True)
        pooled, rows, known = compute_stats(targets), [], self.train_set.instructions
        for text in config.stats_instructions:
            mask = ids == known.index(text) if text in known else torch.zeros_like(ids, dtype=torch.bool)
            if mask.sum() < 2:
                log.warning("stage_stats: no training samples with the instruction %r; its statistics are those of all stages", text)
                rows.append(pooled)
            else:
                rows.append(compute_stats(targets[mask]))
        return {name: torch.stack([row[name] for row in rows]) for name in pooled}

    def _check_observation(self, policy_cfg: dict):
        """The training set's tracked states ``[N, D]`` (None without "state" in the policy's
        observation mode), whose D is the policy's ``tracked_dim``."""
        if "state" not in policy_cfg.get("observation", "image"):
            return None
        tracked = self.train_set.buffer[:].get(keys.TRACKED).float()
        given = policy_cfg.get("tracked_dim")
        if given is not None and given != tracked.shape[-1]:
            raise ValueError(f"policy.tracked_dim={given} but the dataset {self.cfg['data_dir']} has {keys.TRACKED} of size "
                             f"{tracked.shape[-1]}: leave policy.tracked_dim null (it is taken from the dataset).")
        return tracked

    def _resolve_object_frame(self, policy_cfg: dict) -> None:
        """``delta_reference="object"`` (or ``"estimate"``) with no ``delta_state_dims``, ``relative_tracked`` with no
        dims: the suite's object frame (:meth:`~tdhd_rl.envs.tasks.suite.Suite.object_frame_dims`,
        :meth:`~tdhd_rl.envs.tasks.suite.Suite.relative_dims`), checked against the layout the
        demonstrations record."""
        from tdhd_rl.envs.tasks import SUITES

        suite = SUITES[self.cfg["suite"]]
        wants_frame = policy_cfg.get("delta_reference", "state") in ("object", "estimate") and not policy_cfg.get("delta_state_dims")
        wants_relative = policy_cfg.get("relative_tracked") and not policy_cfg.get("relative_state_dims")
        if not (wants_frame or wants_relative):
            return
        recorded = self.train_set.tracked_layout
        if recorded is not None and tuple(tuple(e) for e in recorded) != tuple(tuple(e) for e in suite.tracked_layout):
            raise ValueError(f"suite={suite.name}: its tracked_layout {suite.tracked_layout} is not the one the "
                             f"demonstrations in {self.cfg['data_dir']} record ({recorded}); set suite= to theirs.")
        if wants_frame:
            policy_cfg["delta_state_dims"] = list(suite.object_frame_dims(policy_cfg.get("delta_action_dims") or ()))
        if wants_relative:
            state, tracked = suite.relative_dims()
            policy_cfg["relative_state_dims"], policy_cfg["relative_tracked_dims"] = list(state), list(tracked)

    def _resolve_localization(self, policy_cfg: dict) -> None:
        """A localization head (``policy.localization_weight > 0``) predicts the demonstrations'
        object labels: its ``localization_dim`` is theirs."""
        if not float(policy_cfg.get("localization_weight") or 0) > 0:
            return
        label_dim = self.train_set.label_dim
        if label_dim is None:
            raise ValueError(
                f"policy.localization_weight={policy_cfg['localization_weight']} trains on the object labels "
                f"{keys.OBJECT_LABELS}, but the demonstrations in {self.cfg['data_dir']} have none (/labels/objects): "
                f"they were collected before the labels were stored. Re-collect them (python -m tdhd_rl.collect) or set "
                f"policy.localization_weight=0."
            )
        given = policy_cfg.get("localization_dim")
        if given is not None and given != label_dim:
            raise ValueError(f"policy.localization_dim={given} but the labels in {self.cfg['data_dir']} have {label_dim} dims: "
                             f"leave policy.localization_dim null (it is taken from the dataset).")
        policy_cfg["localization_dim"] = label_dim

    def _localization_frames(self, config: PolicyConfig):
        """``localization_frames``' train and val frames (python -m tdhd_rl.pretrain's shards), or
        ``(None, None)``: labelled views beside the demonstrations, read by the localization loss
        alone (e.g. of the policy's own states: pretrain's ``takeover.checkpoint``)."""
        dirs = self.cfg.get("localization_frames")
        if not dirs:
            return None, None
        if not config.localization:
            raise ValueError(f"localization_frames={dirs} trains the localization head, which policy.localization_weight="
                             f"{config.localization_weight} leaves out: use a policy group with a head (pi0_localize...).")
        train, layout = load_frames(frame_shards(dirs, "train"), cameras=config.cameras)
        if layout != self._layout():
            raise ValueError(f"localization_frames={dirs}: their tracked layout {layout} is not suite={self.cfg['suite']}'s {self._layout()}.")
        val_paths = frame_shards(dirs, "val")
        val = load_frames(val_paths, cameras=config.cameras)[0] if val_paths else None
        log.info("localization_frames: %d train frames (%d of the policy's states), %d held out", train.shape[0],
                 int(train.get(POLICY_DRIVING).sum()), 0 if val is None else val.shape[0])
        return train, val

    def _augment(self, batch: TensorDictBase) -> TensorDictBase:
        """The random shift of ``augment_cameras`` on the batch's views (in place)."""
        cfg = self.cfg
        shifted = cfg.get("augment_cameras")
        for cam in keys.CAMERAS if shifted is None else shifted:
            if cfg.get("augment_shift", 0) and keys.camera_key(cam) in batch.keys(True):
                batch.set(keys.camera_key(cam), random_shift(batch.get(keys.camera_key(cam)), cfg["augment_shift"], self.data_gen))
        return batch

    def _frames_loss(self) -> torch.Tensor:
        """The localization loss on a batch of ``localization_frames`` (views and proprioception
        through the stem and head alone: :meth:`~tdhd_rl.modules.prefix_encoder.PrefixEncoder.locate`)."""
        idx = torch.randint(0, self.frames.shape[0], (self.cfg["localization_frames_batch"],), generator=self.data_gen)
        batch = self._augment(self.frames[idx].exclude(POLICY_DRIVING)).to(self.device)
        noise = self.cfg.get("augment_state_noise", 0.0)
        if noise:
            batch.set(keys.STATE, self.policy.encoder.state_normalizer.jitter(batch.get(keys.STATE), noise, self.data_gen))
        head = self.policy.encoder.localization_head
        return localization_loss(head, self.policy.encoder.locate(batch), batch.get(keys.OBJECT_LABELS))

    # -- checkpoints --------------------------------------------------------------------------
    def _state(self) -> dict:
        # CPU tensors: a checkpoint written on a GPU resumes (and its policy loads) on a CPU
        return on_cpu({
            "step": self.step,
            "policy": self.policy.state_dict(),
            "ema": self.ema.state_dict(),
            "optim": self.optim.state_dict(),
            "data_gen": self.data_gen.get_state(),
            "loss_gen": self.loss.generator.get_state(),
            "config": OmegaConf.to_yaml(OmegaConf.create(self.cfg)),
        })

    def save(self) -> None:
        _save_atomic(self._state(), self.out / CHECKPOINT)
        save_policy(self.ema, self.out / POLICY, extra={"step": self.step})

    def _load(self) -> None:
        state = torch.load(self.out / CHECKPOINT, map_location="cpu", weights_only=True)
        theirs = OmegaConf.to_container(OmegaConf.create(state["config"]), resolve=False).get("policy") or {}
        mine = self.cfg["policy"]
        differ = {k: (mine.get(k), theirs.get(k)) for k in sorted(set(mine) | set(theirs)) if mine.get(k) != theirs.get(k)}
        if differ:
            # e.g. policy=pi0_state in the out_dir of an image run (out_dir defaults to runs/<variant>_<suite>)
            raise ValueError(f"out_dir={self.out} holds a run of another policy config; (this run, that run): {differ}. "
                             f"Set out_dir to a new folder (or resume=false to start over there).")
        self.policy.load_state_dict(state["policy"])
        self.ema.load_state_dict(state["ema"])
        self.optim.load_state_dict(state["optim"])
        self.data_gen.set_state(state["data_gen"])
        self.loss.generator.set_state(state["loss_gen"])
        self.step = int(state["step"])
        log.info("resumed %s at step %d", self.out, self.step)

    # -- loop ---------------------------------------------------------------------------------
    def _lr(self) -> float:
        cfg = self.cfg
        warm = min(1.0, (self.step + 1) / max(1, cfg["warmup_steps"]))
        progress = self.step / max(1, cfg["steps"])
        return cfg["lr"] * warm * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    @torch.no_grad()
    def _ema_update(self) -> None:
        d = self.cfg["ema_decay"]
        for e, p in zip(self.ema.parameters(), self.policy.parameters()):
            e.lerp_(p, 1 - d)
        for e, b in zip(self.ema.buffers(), self.policy.buffers()):
            e.copy_(b)

    @torch.no_grad()
    def validation_loss(self) -> float | None:
        """The EMA policy's loss (its family's: flow matching or DDPM) on the test episodes (None without any)."""
        metrics = self.validation()
        return None if metrics is None else metrics["val_loss"]

    @torch.no_grad()
    def validation(self) -> dict | None:
        """``val_loss``: the EMA policy's loss (its family's, without the localization term) on the test episodes; with a
        localization head also ``val_localization_mm/<camera>``: the median error [mm] of each
        view's estimate of the suite's first tracked point (the needle midpoint, the lesion
        point). None without test episodes."""
        if self.test_set is None:
            return None
        loss = make_loss(self.ema, padding=self.cfg.get("padding", "mask"), generator=torch.Generator().manual_seed(12345))
        head = self.ema.encoder.localization_head
        layout = self._layout() if head is not None else None
        total, count, errors = 0.0, 0, []
        for batch in self.test_set.batches(self.cfg["batch_size"]):
            out = loss(batch.to(self.device, non_blocking=True))
            total += out.get("loss_flow", out["loss"]).item() * batch.shape[0]
            count += batch.shape[0]
            if head is not None:
                errors.append(localization_errors(head, out["localization_prediction"], batch.get(keys.OBJECT_LABELS).to(self.device),
                                                  layout)[layout[0][0]])
        metrics = {"val_loss": total / count}
        if errors:
            err = torch.cat(errors).cpu() * 1000.0  # [N, V] mm
            for v, cam in enumerate(self.policy.config.cameras):
                metrics[f"val_localization_mm/{cam}"] = float(err[:, v].median())
        if self.val_frames is not None:
            metrics.update(self._frames_validation(layout))
        return metrics

    @torch.no_grad()
    def _frames_validation(self, layout) -> dict:
        """``val_frames_localization_mm/<camera>``: the EMA head's median error [mm] on the held-out
        ``localization_frames`` (and ``.../policy_states/<camera>`` on those of the policy's states)."""
        head, errors = self.ema.encoder.localization_head, []
        for start in range(0, self.val_frames.shape[0], 256):
            batch = self.val_frames[start:start + 256].exclude(POLICY_DRIVING).to(self.device)
            errors.append(localization_errors(head, self.ema.encoder.locate(batch), batch.get(keys.OBJECT_LABELS), layout)[layout[0][0]])
        err, driving = torch.cat(errors).cpu() * 1000.0, self.val_frames.get(POLICY_DRIVING)
        metrics = {}
        for v, cam in enumerate(self.policy.config.cameras):
            metrics[f"val_frames_localization_mm/{cam}"] = float(err[:, v].median())
            if driving.any():
                metrics[f"val_frames_localization_mm/policy_states/{cam}"] = float(err[driving, v].median())
        return metrics

    def _layout(self) -> tuple:
        from tdhd_rl.envs.tasks import SUITES

        return tuple(tuple(e) for e in SUITES[self.cfg["suite"]].tracked_layout)

    def run(self, until: int | None = None) -> dict:
        """Train to ``cfg["steps"]`` (or stop early at step ``until``, as an interruption would)."""
        cfg = self.cfg
        stop = cfg["steps"] if until is None else min(until, cfg["steps"])
        bar = tqdm(total=cfg["steps"], initial=self.step, desc=f"training {self.out}", unit="step")
        last = {}
        if self.step == 0 and cfg.get("init_stem"):
            # where the pretrained stem and head start on the test episodes (step 0 of the logs)
            for name, value in (self.validation() or {}).items():
                self.logger.log_scalar(name, value, step=0)
        while self.step < stop:
            for group in self.optim.param_groups:
                group["lr"] = self._lr()
            batch = self._augment(self.train_set.sample(cfg["batch_size"], generator=self.data_gen, balance=cfg.get("balance", "none")))
            out = self.loss(batch.to(self.device, non_blocking=True))
            loss = out["loss"]
            if self.frames is not None:
                frames_loss = self._frames_loss()
                loss = loss + self.policy.config.localization_weight * frames_loss
            self.optim.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), 1.0)
            self.optim.step()
            self._ema_update()
            self.step += 1
            bar.update()
            last = {"loss": loss.item(), "grad_norm": float(grad_norm), "lr": self._lr()}
            for term in ("loss_flow", "loss_localization"):  # the two terms of a localization run
                if term in out.keys():
                    last[term] = out[term].item()
            if self.frames is not None:
                last["loss_localization_frames"] = frames_loss.item()
            if self.step % cfg["log_every"] == 0 or self.step == cfg["steps"]:
                for k, v in last.items():
                    self.logger.log_scalar(k, v, step=self.step)
                bar.set_postfix(loss=f"{last['loss']:.4f}")
            if self.step % cfg["eval_every"] == 0 or self.step == cfg["steps"]:
                metrics = self.validation()
                for name, value in (metrics or {}).items():
                    last[name] = value
                    self.logger.log_scalar(name, value, step=self.step)
            if self.step % cfg["ckpt_every"] == 0 or self.step == cfg["steps"]:
                self.save()
        bar.close()
        return {"step": self.step, **last}


def _init_from(path, config: PolicyConfig):
    """The policy saved at ``path`` (a ``policy.pt``), checked against the run's policy config."""
    from tdhd_rl.modules import load_policy

    if not Path(path).is_file():
        raise FileNotFoundError(f"init_from={path} does not exist (a policy.pt written by python -m tdhd_rl.train).")
    policy = load_policy(path).train()
    mine, theirs = config.to_dict(), policy.config.to_dict()
    differ = {k: (mine[k], theirs[k]) for k in mine if mine[k] != theirs.get(k)}
    if differ:
        raise ValueError(f"init_from={path} was trained with another policy config; (this run, the checkpoint): {differ}. "
                         f"Pick the policy group it was trained with.")
    return policy


def run(cfg) -> dict:
    return Trainer(cfg).run()


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def main(cfg: DictConfig) -> None:
    result = run(cfg)
    print(f"trained to step {result['step']}: " + ", ".join(f"{k}={v:.4g}" for k, v in result.items() if k != "step"))


if __name__ == "__main__":
    main()
