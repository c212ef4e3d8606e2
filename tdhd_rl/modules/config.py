"""Configuration of the flow-matching VLA policy (one dataclass, checked on construction)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from tdhd_rl import keys
from tdhd_rl.modules.normalization import FRAME_REFERENCES
from tdhd_rl.observation import check_observation_mode, observation_groups

__all__ = ["PREDICTIONS", "PolicyConfig"]

FAMILIES = ("flow", "rdt", "octo")  #: the policy families (PolicyConfig.family)
BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")  #: diffusers' beta schedules the diffusion families take
PREDICTIONS = ("velocity", "sample")  #: what the action expert's head predicts (PolicyConfig.prediction)


@dataclass
class PolicyConfig:
    """Sizes and options of the policy. Defaults are the CPU-trainable default model.

    Default sizes (docs/benchmarks.md): prefix encoder 1.9 M parameters (16 tokens per view),
    action expert 0.13 M (15x smaller); one chunk with K = 2 takes ~18 ms on 2 CPU cores, 1.23x
    a single sample; training runs ~136 samples/s at batch 64. A 4-token-per-view, width-128
    encoder trains 2.4x faster but makes the encoder too cheap for the shared-prefix pair to
    pay off (b/a 1.35).

    The prefix encoder (conv stem per view + transformer) is the large network and the action
    expert the small one, as in pi0 (Gemma-2B + Gemma-300M); they share the number of layers,
    heads and head size because every expert layer attends to the prefix keys and values of
    the encoder layer of the same depth.

    ``observation`` picks the groups the prefix encoder reads (docs/policy.md, "Observation
    modes"): the camera views (``"image"``), the tracked object state (``"state"``: no conv stem
    is built) or both; the instruction and the proprioception always. A checkpoint without the
    field (written before the modes existed) reads ``"image"``.
    """

    variant: str = "pi05"  #: "pi0" (state as a suffix token, time mixed into action tokens) or "pi05" (discretized state in the prefix, time through adaptive RMSNorm)
    cameras: tuple[str, ...] = keys.CAMERAS
    image_size: tuple[int, int] = (64, 64)  #: (height, width) the encoder expects
    action_dim: int = 14
    state_dim: int = 28
    horizon: int = 50  #: H, actions per chunk
    tokens_per_view: int = 16  #: image tokens per camera (adaptive pooling to a square grid)
    keypoints_per_view: int = 0  #: extra tokens per camera: spatial-softmax keypoints of the stem's last feature map
    stem_channels: tuple[int, ...] = (16, 32, 64)  #: conv stem, one 3x3 conv per entry
    #: each stem conv's stride, 1 or 2 (empty: 2 for every conv). The keypoints are read off the
    #: last feature map: (2, 2, 1) keeps it at 1/4 of the image (16x16 at 64x64) instead of 1/8
    stem_strides: tuple[int, ...] = ()
    width: int = 256  #: prefix encoder width
    mlp_ratio: int = 4
    expert_width: int = 48  #: action expert width
    expert_mlp_ratio: int = 2
    depth: int = 4  #: layers of both transformers
    heads: int = 4
    head_dim: int = 16
    max_text_tokens: int = 16
    state_bins: int = 256  #: pi05: bins of the discretized state tokens (openpi uses 256)
    num_steps: int = 10  #: Euler steps from tau = 1 (noise) to tau = 0 (actions)
    num_samples: int = 2  #: K trajectories per chunk (1 for fixed-horizon baselines)
    eps: float = 0.1  #: perturbation scale of z_k = z1 + eps * eta_k
    normalization: str = "quantile"  #: "zscore" (pi0) or "quantile" (pi05) for actions and state
    #: action dims predicted relative to the current state (openpi's ``DeltaActions``): the chunk
    #: targets are ``a[t+k, action_dims] - state[t, state_dims]``, turned back into absolute
    #: targets after sampling (:class:`~tdhd_rl.modules.normalization.ActionFrame`). Empty: absolute
    delta_action_dims: tuple[int, ...] = ()
    delta_state_dims: tuple[int, ...] = ()  #: the reference dims they are relative to (same length)
    #: what ``delta_state_dims`` index: ``"state"``, the proprioception (``("observation", "state")``),
    #: or ``"object"``, the tracked object state (``("observation", "tracked")``; needs "state" in
    #: :attr:`observation`): each arm's TCP targets relative to a tracked point.
    #: ``python -m tdhd_rl.train`` fills empty ``delta_state_dims`` from the suite's
    #: :attr:`~tdhd_rl.envs.tasks.suite.Suite.object_frame` (docs/policy.md, "Action frames").
    #: ``"estimate"``: the object frame against the policy's own estimate of the tracked layout
    #: (an image policy's localization head, averaged over :attr:`estimate_cameras`), which the
    #: prefix also reads as one token (docs/policy.md, "The estimated object frame")
    delta_reference: str = "state"
    #: ``delta_reference="estimate"``: the cameras whose head estimates are averaged into the
    #: reference (empty: every camera)
    estimate_cameras: tuple[str, ...] = ()
    #: the groups the policy reads: "image" (camera views), "state" (tracked object state,
    #: ``("observation", "tracked")``) or "image+state"; instruction and proprioception always
    observation: str = "image"
    #: D, the size of ``("observation", "tracked")`` (suite-specific: needle 9, tissue 10); the
    #: state modes need it (``python -m tdhd_rl.train`` takes it from the dataset when None), image mode None
    tracked_dim: int | None = None
    #: relative geometry tokens (state modes): one prefix token per arm holding the tracked point
    #: the arm works at minus its measured TCP position (``tracked[relative_tracked_dims] -
    #: state[relative_state_dims]``, 3 dims per token), normalized with its own statistics: the
    #: vector from the instrument to its target, which the policy otherwise has to form by
    #: subtracting two separately normalized tokens. ``python -m tdhd_rl.train`` fills empty dims
    #: from the suite's object frame (:meth:`~tdhd_rl.envs.tasks.suite.Suite.relative_dims`)
    relative_tracked: bool = False
    relative_state_dims: tuple[int, ...] = ()
    relative_tracked_dims: tuple[int, ...] = ()
    #: one set of action statistics per stage (the stage read from the instruction): the
    #: normalized targets of a contact stage (a grasp a few mm from the tracked point) then span
    #: the model's output range instead of a few hundredths of it next to the reach's centimetres
    #: (docs/policy.md, "Per-stage action statistics"). ``stats_instructions`` are the stages'
    #: instructions, one statistics row each, in order; ``python -m tdhd_rl.train`` fills them
    #: from the suite when empty
    stage_stats: bool = False
    stats_instructions: tuple[str, ...] = ()
    tracked_group: int = 3  #: tracked dims per prefix token (3: one token per tracked 3-D point; the last one zero-padded)
    time_beta: tuple[float, float] = (1.5, 1.0)  #: training time distribution Beta(a, b) * 0.999 + 0.001 (openpi)
    #: what the action expert's output head predicts: ``"velocity"`` (pi0, openpi: ``v = z - A``
    #: directly) or ``"sample"``, the clean chunk ``A_hat`` with the velocity taken as
    #: ``(x_tau - A_hat) / tau``: the same flow and Euler loop, trained with the loss on ``A_hat``
    #: (docs/policy.md, "Sample prediction")
    prediction: str = "velocity"
    #: the policy family (docs/policy.md, "Diffusion baselines"): ``"flow"`` (pi0 / pi0.5 flow
    #: matching, the Euler loop), ``"rdt"`` (RDT-style: the action expert's transformer over the
    #: chunk tokens, attending to the prefix, trained to predict the DDPM noise and sampled with
    #: deterministic DDIM) or ``"octo"`` (Octo-style: readout tokens attending to the prefix and
    #: an MLP diffusion head over the whole chunk, DDPM / DDIM likewise). ``num_steps`` is the
    #: number of Euler or DDIM steps
    family: str = "flow"
    diffusion_timesteps: int = 100  #: rdt, octo: DDPM training timesteps (diffusers' DDPMScheduler)
    beta_schedule: str = "squaredcos_cap_v2"  #: rdt, octo: diffusers' beta schedule (Diffusion Policy's)
    readout_tokens: int = 4  #: octo: readout tokens (each attends to the prefix at every layer)
    octo_hidden: int = 256  #: octo: width of the diffusion head's residual MLP
    octo_blocks: int = 3  #: octo: residual blocks of the diffusion head (Octo's MLPResNet)
    #: the localization head (docs/policy.md, "Localization supervision"): weight of its loss
    #: next to the flow-matching loss (0: no head). It reads each view's spatial-softmax
    #: keypoints (``keypoints_per_view > 0``) and the proprioception and predicts where the
    #: suite's objects are (``("labels", "objects")``, recorded with the demonstrations), so the
    #: keypoints the prefix encoder feeds the transformer are trained to locate them. Training
    #: only (inference never calls the head) unless ``delta_reference="estimate"``
    localization_weight: float = 0.0
    #: D of ``("labels", "objects")`` (python -m tdhd_rl.train takes it from the dataset when None)
    localization_dim: int | None = None
    localization_hidden: int = 128  #: hidden width of the head's per-view MLP
    extra: dict = field(default_factory=dict)  #: free-form notes saved with the checkpoint

    def __post_init__(self):
        self.cameras = tuple(self.cameras)
        self.image_size = tuple(int(v) for v in self.image_size)
        self.stem_channels = tuple(int(v) for v in self.stem_channels)
        # empty: every conv at stride 2 (the field's default, and what files without it meant)
        self.stem_strides = tuple(int(v) for v in self.stem_strides) or (2,) * len(self.stem_channels)
        self.time_beta = tuple(float(v) for v in self.time_beta)
        self.delta_action_dims = tuple(int(v) for v in self.delta_action_dims)
        self.delta_state_dims = tuple(int(v) for v in self.delta_state_dims)
        self.relative_state_dims = tuple(int(v) for v in self.relative_state_dims)
        self.relative_tracked_dims = tuple(int(v) for v in self.relative_tracked_dims)
        self.stats_instructions = tuple(str(v) for v in self.stats_instructions)
        if self.variant not in ("pi0", "pi05"):
            raise ValueError(f"variant must be 'pi0' or 'pi05', got {self.variant!r}.")
        check_observation_mode(self.observation, name="PolicyConfig.observation")
        if self.reads_state:
            if isinstance(self.tracked_dim, bool) or not isinstance(self.tracked_dim, int) or self.tracked_dim < 1:
                raise ValueError(
                    f"observation={self.observation!r} needs tracked_dim, the size of {keys.TRACKED} (a positive "
                    f"integer; python -m tdhd_rl.train takes it from the dataset), got {self.tracked_dim!r}."
                )
        elif self.tracked_dim is not None:
            raise ValueError(f"tracked_dim={self.tracked_dim!r} is only read with 'state' in the observation mode, "
                             f"got observation={self.observation!r}: leave it None.")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}.")
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {self.family!r}.")
        if self.diffusion:
            if self.prediction != "velocity":
                raise ValueError(f"prediction={self.prediction!r} is the flow family's head; family={self.family!r} "
                                 f"predicts the DDPM noise: leave prediction at its default.")
            if self.beta_schedule not in BETA_SCHEDULES:
                raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {self.beta_schedule!r}.")
        if self.normalization not in ("zscore", "quantile"):
            raise ValueError(f"normalization must be 'zscore' or 'quantile', got {self.normalization!r}.")
        for name in ("action_dim", "state_dim", "horizon", "width", "expert_width", "depth", "heads",
                     "head_dim", "num_steps", "num_samples", "max_text_tokens", "state_bins", "tracked_group",
                     "diffusion_timesteps", "readout_tokens", "octo_hidden", "octo_blocks"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        if isinstance(self.keypoints_per_view, bool) or not isinstance(self.keypoints_per_view, int) or self.keypoints_per_view < 0:
            raise ValueError(f"keypoints_per_view must be a non-negative integer, got {self.keypoints_per_view!r}.")
        side = round(self.tokens_per_view ** 0.5)
        if side * side != self.tokens_per_view:
            raise ValueError(f"tokens_per_view must be a square number (a pooled grid), got {self.tokens_per_view}.")
        if len(self.delta_action_dims) != len(self.delta_state_dims):
            raise ValueError(
                f"delta_action_dims {list(self.delta_action_dims)} and delta_state_dims "
                f"{list(self.delta_state_dims)} must have the same length."
            )
        if self.delta_reference not in FRAME_REFERENCES:
            raise ValueError(f"delta_reference must be one of {FRAME_REFERENCES}, got {self.delta_reference!r}.")
        if self.delta_reference == "object" and not self.reads_state:
            raise ValueError(f"delta_reference='object' predicts actions relative to {keys.TRACKED}: it needs 'state' in "
                             f"the observation mode, got observation={self.observation!r}.")
        self._check_localization()
        self._check_estimate()
        reference_size = {"state": self.state_dim, "object": self.tracked_dim, "estimate": self.localization_dim}[self.delta_reference]
        # two action dims may share a reference (both arms relative to the needle midpoint)
        for name, dims, size, distinct in (("delta_action_dims", self.delta_action_dims, self.action_dim, True),
                                           ("delta_state_dims", self.delta_state_dims, reference_size, False)):
            bad = [d for d in dims if not 0 <= d < size]
            if bad or (distinct and len(set(dims)) != len(dims)):
                raise ValueError(f"{name} must be {'distinct ' if distinct else ''}indices in [0, {size}), got {list(dims)}.")
        self._check_relative()
        if self.stats_instructions and not self.stage_stats:
            raise ValueError("stats_instructions are only read with stage_stats=True.")
        if len(set(self.stats_instructions)) != len(self.stats_instructions):
            raise ValueError(f"stats_instructions must be distinct, got {list(self.stats_instructions)}.")
        if self.reads_image and not self.cameras:
            raise ValueError("the policy needs at least one camera.")
        if len(self.stem_strides) != len(self.stem_channels) or set(self.stem_strides) - {1, 2}:
            raise ValueError(f"stem_strides must give a stride of 1 or 2 for each of the {len(self.stem_channels)} stem_channels "
                             f"{list(self.stem_channels)}, got {list(self.stem_strides)}.")
        if min(self.image_size) < math.prod(self.stem_strides):
            raise ValueError(f"image_size {self.image_size} is too small for the stem's strides {list(self.stem_strides)}.")
        if not self.eps > 0:
            raise ValueError(f"eps must be positive, got {self.eps!r}.")
        if self.diffusion and self.num_steps > self.diffusion_timesteps:
            raise ValueError(f"num_steps={self.num_steps} DDIM steps need at least as many DDPM timesteps, got "
                             f"diffusion_timesteps={self.diffusion_timesteps}.")

    def _check_localization(self) -> None:
        weight = self.localization_weight
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not 0 <= weight < float("inf"):
            raise ValueError(f"localization_weight must be a finite number >= 0, got {weight!r}.")
        self.localization_weight = float(weight)
        if not self.localization:
            if self.localization_dim is not None:
                raise ValueError(f"localization_dim={self.localization_dim!r} is only read with localization_weight > 0.")
            return
        if not self.reads_image or self.keypoints_per_view < 1:
            raise ValueError(
                f"localization_weight={weight} trains a head on the views' spatial-softmax keypoints: it needs "
                f"'image' in the observation mode (got {self.observation!r}) and keypoints_per_view >= 1 (got "
                f"{self.keypoints_per_view})."
            )
        for name in ("localization_dim", "localization_hidden"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"localization_weight > 0 needs {name}, a positive integer (python -m tdhd_rl.train "
                                 f"takes localization_dim from the dataset's {keys.OBJECT_LABELS}), got {value!r}.")

    def _check_estimate(self) -> None:
        self.estimate_cameras = tuple(self.estimate_cameras)
        if self.delta_reference != "estimate":
            if self.estimate_cameras:
                raise ValueError(f"estimate_cameras={list(self.estimate_cameras)} are only read with delta_reference='estimate', "
                                 f"got delta_reference={self.delta_reference!r}.")
            return
        if not self.localization:
            raise ValueError("delta_reference='estimate' predicts actions relative to the localization head's estimate: it "
                             "needs the head (localization_weight > 0, e.g. policy=pi0_localize).")
        unknown = [c for c in self.estimate_cameras if c not in self.cameras]
        if unknown or len(set(self.estimate_cameras)) != len(self.estimate_cameras):
            raise ValueError(f"estimate_cameras must be distinct cameras of the policy {list(self.cameras)}, got "
                             f"{list(self.estimate_cameras)}.")

    @property
    def estimate_views(self) -> tuple[int, ...]:
        """The indices into :attr:`cameras` of the views averaged into the estimated reference."""
        return tuple(self.cameras.index(c) for c in self.estimate_cameras) or tuple(range(len(self.cameras)))

    @property
    def estimate_tokens(self) -> int:
        """Prefix tokens of the object estimate (1 with ``delta_reference="estimate"``, else 0)."""
        return int(self.delta_reference == "estimate")

    @property
    def method(self) -> str:
        """The policy's name in the tables (metrics.json's ``policy``): the variant (``pi0``,
        ``pi05``) for the flow family, the family (``rdt``, ``octo``) for a diffusion one."""
        return self.variant if self.family == "flow" else self.family

    @property
    def diffusion(self) -> bool:
        """Whether the policy is a diffusion one (``family`` rdt or octo: DDPM training, DDIM sampling)."""
        return self.family != "flow"

    @property
    def localization(self) -> bool:
        """Whether the policy has a localization head (``localization_weight > 0``)."""
        return self.localization_weight > 0

    def _check_relative(self) -> None:
        if not self.relative_tracked:
            if self.relative_state_dims or self.relative_tracked_dims:
                raise ValueError("relative_state_dims / relative_tracked_dims are only read with relative_tracked=True.")
            return
        if not self.reads_state:
            raise ValueError(f"relative_tracked=True reads {keys.TRACKED}: it needs 'state' in the observation mode, "
                             f"got observation={self.observation!r}.")
        sd, td = self.relative_state_dims, self.relative_tracked_dims
        if not sd or len(sd) != len(td) or len(sd) % 3:
            raise ValueError(
                f"relative_tracked=True needs relative_state_dims and relative_tracked_dims of the same length, a "
                f"multiple of 3 (one 3-D vector per token; python -m tdhd_rl.train fills them from the suite), got "
                f"{list(sd)} and {list(td)}.")
        for name, dims, size in (("relative_state_dims", sd, self.state_dim), ("relative_tracked_dims", td, self.tracked_dim)):
            if any(not 0 <= d < size for d in dims):
                raise ValueError(f"{name} must be indices in [0, {size}), got {list(dims)}.")

    @property
    def relative_tokens(self) -> int:
        """Prefix tokens of the relative geometry (0 without :attr:`relative_tracked`)."""
        return len(self.relative_state_dims) // 3 if self.relative_tracked else 0

    @property
    def reads_image(self) -> bool:
        """Whether the policy reads the camera views (``"image"`` in :attr:`observation`)."""
        return "image" in observation_groups(self.observation)

    @property
    def reads_state(self) -> bool:
        """Whether the policy reads the tracked object state (``"state"`` in :attr:`observation`)."""
        return "state" in observation_groups(self.observation)

    @property
    def tracked_tokens(self) -> int:
        """Prefix tokens of the tracked state: ``ceil(tracked_dim / tracked_group)`` (0 without it)."""
        return -(-self.tracked_dim // self.tracked_group) if self.reads_state else 0

    def observation_keys(self) -> list:
        """The observation entries of the groups this policy reads (beside the state and the
        instruction, which every mode has): each camera's image key and/or ``keys.TRACKED``."""
        return ([keys.camera_key(c) for c in self.cameras] if self.reads_image else []) + (
            [keys.TRACKED] if self.reads_state else [])

    def to_dict(self) -> dict:
        return asdict(self)
