"""Typed schemas of the Hydra apps' configs, registered in Hydra's ConfigStore.

Each app's primary config (``conf/<app>.yaml``) names its schema first in its defaults list
(``- evaluate_schema``), so Hydra checks every value's type while composing: ``episodes=abc``
fails with ``Value 'abc' of type 'str' could not be converted to Integer ... full_key:
episodes``, an unknown key fails too. The ranges (``episodes >= 1``, ``0 < quantile <= 1``) are
checked by each schema's ``__post_init__``, which runs when the app calls :func:`checked` on its
config (a Hydra ``DictConfig`` or a plain dict: the apps are callable as functions), with an
error that names the key and the value. Checks that need more than the config (a checkpoint on
disk, the tasks of a suite, the policy's image size) stay in the apps.

The defaults here are the ones ``conf/<app>.yaml`` documents (``tests/test_config_schema.py``
holds them equal). The strategy configs' bases ``strategy/base_<name>`` are built from the
strategies' constructors (:func:`strategy_node`: TDHD's defaults are
:data:`tdhd_rl.transforms.tdhd.DEFAULTS`), and ``conf/strategy/<name>.yaml`` extends them, so
every default is written once, in the code; ``strategy/base_fixed`` takes its ``s`` from TDHD's
``s_max``.

>>> cfg = checked(EvaluateConfig, {"checkpoint": "policy.pt", "episodes": 4})
>>> cfg["episodes"], cfg["num_envs"]
(4, 2)
>>> checked(EvaluateConfig, {"episodes": 0})
Traceback (most recent call last):
...
ValueError: episodes must be a positive integer, got 0.
"""
from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from tdhd_rl.transforms.tdhd import DEFAULTS as TDHD_DEFAULTS

__all__ = ["STRATEGY_BASES", "CalibrateConfig", "calibration_rule", "calibration_strategy", "check_device", "strategy_node", "CollectConfig", "TrackerConfig", "DeployConfig", "EvaluateConfig", "PretrainConfig", "RTCConfig", "TrainConfig", "checked", "register"]

COLLECTORS = ("single", "multi_sync")
#: what an evaluation's seeds are for: the reported trials, or choosing s_best (summarize)
SPLITS = ("evaluation", "calibration")
LOGGERS = ("csv", "tensorboard")


def _at_least(name: str, value: int, minimum: int) -> None:
    if value < minimum:
        kind = "positive" if minimum == 1 else "non-negative" if minimum == 0 else f">= {minimum}"
        raise ValueError(f"{name} must be a {kind} integer, got {value!r}.")


def _one_of(name: str, value: str, options: tuple[str, ...]) -> None:
    if value not in options:
        raise ValueError(f"{name} must be one of {options}, got {value!r}.")


def _check_state_noise(scale: float) -> None:
    """The proprioception noise's scale: >= 0, in units of each state dim's std."""
    if not scale >= 0.0:
        raise ValueError(f"augment_state_noise must be >= 0 (in units of each proprioception dim's std), got {scale!r}.")


def _check_augment(shift: int, cameras) -> None:
    """The random-shift augmentation's settings: ``shift`` pixels (>= 0) on ``cameras`` (None: all)."""
    if shift < 0:
        raise ValueError(f"augment_shift must be a non-negative integer (pixels), got {shift!r}.")
    if cameras is not None:
        from tdhd_rl import keys

        unknown = [c for c in cameras if c not in keys.CAMERAS]
        if unknown:
            raise ValueError(f"augment_cameras: unknown camera(s) {unknown}; the cameras are {list(keys.CAMERAS)} "
                             f"(null: every camera).")


def check_device(value: str, *, key: str = "device") -> None:
    """``value`` names a torch device this machine has: ``cpu``, or ``cuda`` / ``cuda:<index>``
    with a CUDA build of torch and a GPU (the paths tested; the envs always step on the CPU)."""
    import torch

    try:
        device = torch.device(value)
    except (RuntimeError, TypeError):
        raise ValueError(f"{key} must name a torch device ('cpu', 'cuda', 'cuda:0'), got {value!r}.") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"{key} must be 'cpu' or a cuda device ('cuda', 'cuda:0'), got {value!r}.")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{key}={value!r} but torch.cuda.is_available() is False: install a CUDA build of torch "
                         f"(make test TORCH_SPEC=...) or set {key}=cpu.")


def checked(schema: type, cfg) -> dict:
    """``cfg`` merged onto ``schema``: types checked (an error names the key and the value),
    missing keys filled with the schema's defaults, ranges checked by ``__post_init__``.
    Returns a plain, resolved dict."""
    merged = OmegaConf.merge(OmegaConf.structured(schema), cfg)
    OmegaConf.to_object(merged)  # builds the dataclass: runs __post_init__
    return OmegaConf.to_container(merged, resolve=True)


# -- evaluate ---------------------------------------------------------------------------------
@dataclass
class VideoConfig:
    episodes: int = 2  #: multi-view GIFs of env 0's first episodes (0: none)
    every: int = 2  #: keep every n-th control step
    scale: int = 2  #: nearest-neighbour upscaling of the views

    def __post_init__(self):
        _at_least("video.episodes", self.episodes, 0)
        _at_least("video.every", self.every, 1)
        _at_least("video.scale", self.scale, 1)


@dataclass
class RTCConfig:
    """Real-time chunking (:class:`~tdhd_rl.transforms.RealTimeChunking`, docs/execution.md) on top
    of the strategy: the next chunk inpainted against the actions the arm keeps executing."""

    enabled: bool = False
    schedule: str = "exp"  #: the soft mask: exp (the paper's), linear, ones, zeros (hard masking)
    max_guidance_weight: float = 5.0  #: beta, the clip of the guidance weight (the paper's 5)

    def __post_init__(self):
        from tdhd_rl.transforms.rtc import SCHEDULES

        _one_of("rtc.schedule", self.schedule, SCHEDULES)
        if not 0.0 <= self.max_guidance_weight < float("inf"):
            raise ValueError(f"rtc.max_guidance_weight must be finite and >= 0, got {self.max_guidance_weight!r}.")


def _env_observation_unset() -> dict:
    # evaluate builds the env the checkpoint reads: env.observation null is the checkpoint's mode
    return {"observation": None}


@dataclass
class EvaluateConfig:
    #: the env group (conf/env/*.yaml); ``observation`` null: the checkpoint's observation mode
    env: Any = field(default_factory=_env_observation_unset)
    strategy: Any = None  #: the strategy group (conf/strategy/*.yaml)
    checkpoint: str = "runs/pi0_needle/policy.pt"
    episodes: int = 50
    num_envs: int = 2
    parallel: bool = False
    collector: str = "single"
    chunks_per_batch: int = 8
    seed: int = 1000
    split: str = "evaluation"  #: evaluation (the reported trials) or calibration (choosing s_best)
    resume: bool = True  #: a finished run of the same cell in out_dir is kept, not re-run
    hold_steps: int = 1
    latency: str = "hold"  #: what the arm does during the hold_steps of inference: hold, or concurrent
    rtc: RTCConfig = field(default_factory=RTCConfig)
    #: steps a closing jaw command is held for (JawClosureHold); 0: off, the chunk's jaw commands as sampled
    jaw_hold: int = 0
    threads: int = 2
    device: str = "cpu"  #: where the policy runs (the envs and the execution stack stay on the CPU)
    compile: bool = False  #: the denoiser's per-step head through torch.compile (policy.set_compiled)
    out_dir: str = "."
    video: VideoConfig = field(default_factory=VideoConfig)
    strategy_name: Optional[str] = None  #: the conf/strategy choice; the app sets it from Hydra's choices
    #: the disturbances' name (the conf/disturbances choice and any env.disturbances override);
    #: the app sets it, summarize labels conditions with it
    disturbances_name: Optional[str] = None

    def __post_init__(self):
        if self.collector not in COLLECTORS:
            raise ValueError(f"collector must be 'single' or 'multi_sync', got {self.collector!r}.")
        for name in ("episodes", "num_envs", "chunks_per_batch", "threads"):
            _at_least(name, getattr(self, name), 1)
        _at_least("hold_steps", self.hold_steps, 0)
        _at_least("jaw_hold", self.jaw_hold, 0)
        from tdhd_rl.transforms.chunk_executor import LATENCIES

        _one_of("latency", self.latency, LATENCIES)
        _one_of("split", self.split, SPLITS)
        if self.rtc.enabled and self.latency != "concurrent":
            raise ValueError(
                f"rtc.enabled=true inpaints the next chunk against the actions the arm keeps executing while it is "
                f"computed: it needs latency=concurrent, got latency={self.latency!r}."
            )
        check_device(self.device)


# -- deploy -----------------------------------------------------------------------------------
@dataclass
class DeployConfig:
    #: the hardware env (conf/env/hardware.yaml); ``env.observation`` (null: the checkpoint's
    #: observation mode) is resolved against the checkpoint before the env is built
    env: Any = field(default_factory=_env_observation_unset)
    strategy: Any = None
    checkpoint: str = "checkpoints/pi0_needle.pt"
    episodes: int = 1
    hold_steps: int = 0
    jaw_hold: int = 0  #: steps a closing jaw command is held (JawClosureHold); 0: off
    threads: int = 2
    compile: bool = False  #: the denoiser's per-step head through torch.compile (policy.set_compiled)
    out_dir: str = "."

    def __post_init__(self):
        _at_least("episodes", self.episodes, 1)
        _at_least("hold_steps", self.hold_steps, 0)
        _at_least("jaw_hold", self.jaw_hold, 0)
        _at_least("threads", self.threads, 1)


# -- collect ----------------------------------------------------------------------------------
@dataclass
class PerturbConfig:
    rate: float = 0.0
    scale: float = 0.003
    start_steps: int = 0

    def __post_init__(self):
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError(f"perturb.rate must be in [0, 1], got {self.rate!r}.")
        if not 0.0 <= self.scale <= 0.05:
            raise ValueError(f"perturb.scale must be in [0, 0.05] m, got {self.scale!r}.")
        _at_least("perturb.start_steps", self.start_steps, 0)


@dataclass
class TakeoverConfig:
    checkpoint: Optional[str] = None
    max_step: Any = 60  #: an integer, or one per task (checked against the tasks by the app)
    execute: int = 10

    def __post_init__(self):
        _at_least("takeover.execute", self.execute, 1)


@dataclass
class TrackerConfig:
    """The tracker model of the tracked object state: :class:`tdhd_rl.envs.Tracker`'s fields
    (its ranges are checked by the app with ``Tracker`` itself; importing it here would make
    every importer of this module, the policy package included, import the envs)."""

    sigma: float = 0.0005
    dropout: float = 0.0
    latency: int = 0


@dataclass
class CollectConfig:
    suite: str = "needle"
    tasks: Optional[List[str]] = None
    episodes_per_task: int = 100
    train_fraction: float = 0.8
    out_dir: str = "data/${suite}"
    image_size: List[int] = field(default_factory=lambda: [64, 64])
    observation: str = "image"  #: image (and image+state): views and tracked state; state: the tracked state only, nothing rendered
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    seed: int = 0
    perturb: PerturbConfig = field(default_factory=PerturbConfig)
    takeover: TakeoverConfig = field(default_factory=TakeoverConfig)
    max_attempts: int = 5
    workers: int = 2
    export_lerobot: Optional[str] = None

    def __post_init__(self):
        if not 1 <= self.episodes_per_task <= 1000:
            raise ValueError(f"episodes_per_task must be an integer in [1, 1000], got {self.episodes_per_task!r}.")
        if not 0.0 <= self.train_fraction <= 1.0:
            raise ValueError(f"train_fraction must be in [0, 1], got {self.train_fraction!r}.")
        _at_least("workers", self.workers, 1)
        if not 1 <= self.max_attempts <= 10:
            raise ValueError(f"max_attempts must be an integer in [1, 10], got {self.max_attempts!r}.")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size must be [height, width] in pixels, got {list(self.image_size)!r}.")
        from tdhd_rl.observation import mode_parts

        mode_parts(self.observation, name="collect.observation")


# -- train ------------------------------------------------------------------------------------
@dataclass
class TrainConfig:
    policy: Any = None  #: the policy group (conf/policy/*.yaml): PolicyConfig's fields
    suite: str = "needle"
    data_dir: Any = "data/${suite}"  #: a folder, or a list of folders pooled
    tasks: Optional[List[str]] = None
    out_dir: str = "runs/${policy.variant}_${suite}"
    seed: int = 0
    steps: int = 6000
    batch_size: int = 64
    lr: float = 3.0e-4
    weight_decay: float = 1.0e-4
    warmup_steps: int = 200
    ema_decay: float = 0.999
    eval_every: int = 500
    ckpt_every: int = 500
    log_every: int = 50
    logger: str = "csv"
    augment_shift: int = 4
    #: the cameras the random shift applies to (None: every camera). A wrist camera moves with
    #: the jaws, so a shift of its image moves the target against them (4 px is 2 mm at the
    #: reach: scripts/view_resolution.py); the exterior view's shift moves both alike
    augment_cameras: Optional[List[str]] = None
    #: Gaussian noise on the proprioception the encoder reads, in units of each dim's std over the
    #: demonstrations (0: off); the targets stay the measured state's (docs/data.md, "Training")
    augment_state_noise: float = 0.0
    padding: str = "mask"
    balance: str = "none"
    stride: int = 1
    storage: str = "memory"
    init_from: Optional[str] = None
    #: a stem.pt of python -m tdhd_rl.pretrain: the conv stem and the localization head start from it
    init_stem: Optional[str] = None
    #: labelled frames (python -m tdhd_rl.pretrain's shards: a frames folder, or a list) whose
    #: train shards add a batch to the localization loss at every step (docs/policy.md)
    localization_frames: Any = None
    localization_frames_batch: int = 32
    resume: bool = True
    threads: int = 2
    device: str = "cpu"  #: where the policy, the loss and each batch live (sampling stays on the CPU)

    def __post_init__(self):
        for name in ("steps", "batch_size", "eval_every", "ckpt_every", "log_every", "stride", "threads", "localization_frames_batch"):
            _at_least(name, getattr(self, name), 1)
        _at_least("warmup_steps", self.warmup_steps, 0)
        _check_augment(self.augment_shift, self.augment_cameras)
        _check_state_noise(self.augment_state_noise)
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}.")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr!r}.")
        if self.logger not in LOGGERS:
            raise ValueError(f"logger must be 'csv' or 'tensorboard', got {self.logger!r}.")
        from tdhd_rl.modules.policy import PADDING_MODES

        _one_of("padding", self.padding, PADDING_MODES)
        from tdhd_rl.data.dataset import BALANCE_MODES

        _one_of("balance", self.balance, BALANCE_MODES)
        check_device(self.device)
        if self.init_from and self.init_stem:
            raise ValueError(f"init_from={self.init_from!r} and init_stem={self.init_stem!r} both set: init_from holds a whole "
                             f"policy (its stem included); choose one.")


# -- pretrain ---------------------------------------------------------------------------------
@dataclass
class PretrainConfig:
    policy: Any = None  #: the policy group whose conv stem and localization head are pretrained
    suite: str = "needle"
    tasks: Optional[List[str]] = None
    frames_dir: str = "data/${suite}_frames"
    episodes_per_task: int = 600
    episodes_per_shard: int = 50
    render_probability: float = 0.15
    train_fraction: float = 0.9
    seed: int = 50000
    #: frames along a learned policy's rollouts: it drives each episode's first k steps (tdhd_rl.data.frames)
    takeover: TakeoverConfig = field(default_factory=TakeoverConfig)
    workers: int = 2
    out_dir: str = "runs/pretrain_${suite}"
    steps: int = 3000  #: 0: render the frames only
    batch_size: int = 128
    lr: float = 1.0e-3
    weight_decay: float = 1.0e-4
    warmup_steps: int = 100
    augment_shift: int = 4
    augment_cameras: Optional[List[str]] = field(default_factory=lambda: ["exterior"])
    #: Gaussian noise on the proprioception the head reads, x each dim's std (as train's)
    augment_state_noise: float = 0.0
    eval_every: int = 250
    log_every: int = 50
    resume: bool = True
    threads: int = 2

    def __post_init__(self):
        for name in ("episodes_per_task", "episodes_per_shard", "workers", "batch_size", "eval_every", "log_every", "threads"):
            _at_least(name, getattr(self, name), 1)
        _at_least("warmup_steps", self.warmup_steps, 0)
        _at_least("steps", self.steps, 0)
        if self.episodes_per_task % self.episodes_per_shard:
            raise ValueError(f"episodes_per_task={self.episodes_per_task} must be a multiple of episodes_per_shard="
                             f"{self.episodes_per_shard} (the shards are whole).")
        if not 0.0 < self.render_probability <= 1.0:
            raise ValueError(f"render_probability must be in (0, 1], got {self.render_probability!r}.")
        _check_state_noise(self.augment_state_noise)
        if not 0.0 < self.train_fraction < 1.0:
            raise ValueError(f"train_fraction must be in (0, 1) (some shards are held out), got {self.train_fraction!r}.")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr!r}.")
        _check_augment(self.augment_shift, self.augment_cameras)


# -- strategies -------------------------------------------------------------------------------
def strategy_node(target: str) -> dict:
    """The config of the strategy class ``target`` (``"tdhd_rl.transforms.AgreementGate"``) with
    its constructor's defaults: ``{"_target_": target, <keyword argument>: <default>, ...}``, the
    ``*_key`` arguments left out (they keep their defaults)."""
    import importlib

    module, name = target.rsplit(".", 1)
    cls = getattr(importlib.import_module(module), name)
    params = inspect.signature(cls).parameters.values()
    return {"_target_": target, **{p.name: p.default for p in params
                                   if p.kind is p.KEYWORD_ONLY and p.default is not p.empty and not p.name.endswith("_key")}}


#: ``strategy/base_<name>`` in the ConfigStore: the class each base config instantiates
STRATEGY_BASES = {
    "tdhd": "tdhd_rl.transforms.TDHDTransform",
    "agreement": "tdhd_rl.transforms.AgreementGate",
    "denoising_spread": "tdhd_rl.transforms.DenoisingSpreadGate",
    "temporal_ensemble": "tdhd_rl.transforms.TemporalEnsemble",
}


# -- calibrate --------------------------------------------------------------------------------
@dataclass
class CalibrateConfig:
    #: the strategy group (conf/strategy/*.yaml): a thresholded strategy whose thresholds are
    #: calibrated (its other settings are kept); null: TDHD with its defaults (strategy/base_tdhd)
    strategy: Any = None
    checkpoint: str = "runs/pi0_needle/policy.pt"
    suite: str = "needle"
    data_dir: str = "data/${suite}"
    tasks: Optional[List[str]] = None
    split: str = "test"
    observations: int = 1024
    batch_size: int = 64
    quantile: float = 0.95
    #: set, these replace the strategy's (``s_max=20`` is ``strategy.s_max=20``); null: the strategy's
    s_min: Optional[int] = None
    s_max: Optional[int] = None
    xi: Optional[float] = None
    seed: int = 0
    threads: int = 2
    out: str = "tdhd_calibrated.yaml"
    report_dir: Optional[str] = None

    def __post_init__(self):
        from tdhd_rl.transforms.horizon_rule import validate_rule_parameters

        for name in ("observations", "batch_size", "threads"):
            _at_least(name, getattr(self, name), 1)
        if not 0.0 < self.quantile <= 1.0:
            raise ValueError(f"quantile must be in (0, 1], got {self.quantile!r}.")
        rule = calibration_rule(self.strategy, s_min=self.s_min, s_max=self.s_max, xi=self.xi)
        validate_rule_parameters(theta_abs=TDHD_DEFAULTS["theta_abs"], r_thresh=TDHD_DEFAULTS["r_thresh"], **rule)


def calibration_strategy(strategy, **overrides) -> dict:
    """The strategy config calibration starts from: ``strategy`` (a config with ``_target_``;
    None: TDHD's base), with the ``overrides`` that are not None (calibrate's ``s_min``, ``s_max``,
    ``xi``) in place of its own."""
    base = dict(strategy) if isinstance(strategy, Mapping) else strategy_node(STRATEGY_BASES["tdhd"])
    return {**base, **{k: v for k, v in overrides.items() if v is not None}}


def calibration_rule(strategy, **overrides) -> dict:
    """``s_min``, ``s_max``, ``xi`` of :func:`calibration_strategy` (the rule's defaults where the
    config has none)."""
    config = calibration_strategy(strategy, **overrides)
    return {k: config.get(k, TDHD_DEFAULTS[k]) for k in ("s_min", "s_max", "xi")}


def register() -> None:
    """Store the schemas (``<app>_schema``) and the strategy bases in Hydra's ConfigStore."""
    cs = ConfigStore.instance()
    for name, schema in (("evaluate", EvaluateConfig), ("deploy", DeployConfig), ("collect", CollectConfig),
                         ("train", TrainConfig), ("pretrain", PretrainConfig), ("calibrate", CalibrateConfig)):
        cs.store(name=f"{name}_schema", node=schema)
    for name, target in STRATEGY_BASES.items():
        cs.store(group="strategy", name=f"base_{name}", node=strategy_node(target))
    # Fixed s_max: the whole horizon TDHD may execute; sweep strategy.s for the paper's s in {5, ..., 25}
    cs.store(group="strategy", name="base_fixed",
             node={"_target_": "tdhd_rl.transforms.FixedHorizon", "s": TDHD_DEFAULTS["s_max"], "num_samples": 1})


register()
