"""Every TensorDict key tdhd_rl reads or writes, in one place.

The layout is torchrl's canonical VLA schema (:mod:`torchrl.data.vla.schema`): images under
``("observation", "image", <camera>)`` as uint8 ``C x H x W``, proprioception at
``("observation", "state")``, the instruction at the root as ``"language_instruction"`` and the
policy output under ``"vla_action"``. Constants that torchrl already defines are imported from it,
not re-spelled, so torchrl's VLA policies (:class:`~torchrl.modules.vla.VLAWrapperBase`), datasets
and transforms (:meth:`~torchrl.envs.transforms.MultiAction.from_vla`,
:class:`~torchrl.envs.transforms.ActionChunkTransform`) read and write the same entries as ours.

Every constructor in the project takes its keys as keyword arguments defaulting to these.
"""
from __future__ import annotations

from torchrl.data.vla.schema import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    OBSERVATION_KEY,
    STATE_KEY,
    VLA_ACTION_KEY,
)

__all__ = [
    "ACTION",
    "ACTION_IS_PAD",
    "CAMERAS",
    "CHUNK",
    "CLEAN_ESTIMATES",
    "DENOISING_SPREAD",
    "DEPTH",
    "DIVERGENCE",
    "DONE",
    "ENSEMBLE_SHIFT",
    "EXEC",
    "EXEC_DENOISING_SPREAD",
    "EXEC_DIVERGENCE",
    "EXEC_ENSEMBLE_SHIFT",
    "EXEC_HELD",
    "EXEC_LEN",
    "EXEC_REQUESTED",
    "EXEC_SPREAD",
    "EXEC_STEPS",
    "EXEC_TRACE",
    "EXTERIOR",
    "IMAGE",
    "INSTRUCTION",
    "INSTRUMENT",
    "JOINT_POS",
    "LEFT_WRIST",
    "NOISE",
    "NOISE_IN",
    "OBJECT_ESTIMATE",
    "OBSERVATION",
    "PRIVILEGED",
    "RENDER",
    "REWARD",
    "RIGHT_WRIST",
    "SAFETY",
    "SAMPLES",
    "SPREAD",
    "STAGE",
    "STATE",
    "SUCCESS",
    "TCP_POSE",
    "TERMINATED",
    "TRACKED",
    "TRACKED_VALID",
    "TRUNCATED",
    "VLA_ACTION",
    "camera_key",
    "depth_key",
    "success_key",
]

# -- torchrl canonical VLA schema ------------------------------------------------------------
OBSERVATION = OBSERVATION_KEY  #: root of the observation sub-tensordict
IMAGE = IMAGE_KEY  #: ("observation", "image"): one uint8 C x H x W entry per camera below it
STATE = STATE_KEY  #: ("observation", "state"): proprioception, concatenated (order in envs docs)
INSTRUCTION = INSTRUCTION_KEY  #: "language_instruction": the current stage's text
ACTION = ACTION_KEY  #: "action": one per-step env action (14-D for the dual-arm envs)
VLA_ACTION = VLA_ACTION_KEY  #: "vla_action": root of the policy output
CHUNK = ACTION_CHUNK_KEY  #: ("vla_action", "chunk"): the chunk to execute, [*B, H, A]
ACTION_IS_PAD = ACTION_IS_PAD_KEY  #: "action_is_pad": [*B, H] chunk steps past an episode end

# -- policy outputs beside the chunk -----------------------------------------------------------
#: K sampled trajectories of one chunk, [*B, K, H, A]; sample 0 is the primary trajectory A1.
SAMPLES = (VLA_ACTION_KEY, "samples")
#: the initial noises the sampler integrated, [*B, K, H, A] (z1, z1 + eps * eta_k, ...).
NOISE = (VLA_ACTION_KEY, "noise")
#: optional noise to integrate instead of drawing one, [*B, K, H, A] (reproducibility, tests).
NOISE_IN = (VLA_ACTION_KEY, "noise_in")
#: the policy's own estimate of the tracked layout (the localization head's, averaged over
#: ``PolicyConfig.estimate_cameras``), float [*B, D], metres: the reference of a chunk predicted
#: in the estimated object frame (``delta_reference="estimate"``), which the unnormalizer adds back.
OBJECT_ESTIMATE = (VLA_ACTION_KEY, "object_estimate")
#: number of leading chunk actions to execute, int64 [*B] (written by a horizon strategy).
EXEC_LEN = (VLA_ACTION_KEY, "exec_len")
#: step-wise divergence between the sampled trajectories, float [*B, H] (TDHDTransform, FixedHorizon).
DIVERGENCE = (VLA_ACTION_KEY, "divergence")
#: step-wise spread of the K samples, float [*B, H] (AgreementGate): the largest distance of a
#: sample to the samples' mean, or between two samples.
SPREAD = (VLA_ACTION_KEY, "spread")
#: the clean-action estimates ``x0_hat = x_tau - tau * v`` of the sampler's last two Euler steps,
#: [*B, K, 2, H, A] (step n-1, then step n; normalized action space). Written only when a strategy
#: asks for it (``FlowMatchingPolicy.set_extra_outputs``).
CLEAN_ESTIMATES = (VLA_ACTION_KEY, "clean_estimates")
#: step-wise distance between those two clean estimates of sample 0, float [*B, H]
#: (DenoisingSpreadGate).
DENOISING_SPREAD = (VLA_ACTION_KEY, "denoising_spread")
#: step-wise distance between the ensembled chunk and the newest prediction, float [*B, H]
#: (TemporalEnsemble): how far the older predictions moved each action.
ENSEMBLE_SHIFT = (VLA_ACTION_KEY, "ensemble_shift")

# -- named parts of the dual-arm observation -------------------------------------------------
EXTERIOR = "exterior"  #: exterior RGB-D camera (RGB under IMAGE, depth under DEPTH)
LEFT_WRIST = "left_wrist"  #: left wrist RGB camera
RIGHT_WRIST = "right_wrist"  #: right wrist RGB camera
CAMERAS = (EXTERIOR, LEFT_WRIST, RIGHT_WRIST)
DEPTH = (OBSERVATION_KEY, "depth")  #: float32 1 x H x W depth maps in metres, per camera
JOINT_POS = (OBSERVATION_KEY, "joint_pos")  #: [12] joint positions, left arm then right arm
TCP_POSE = (OBSERVATION_KEY, "tcp_pose")  #: [12] per arm position (3) + rotation vector (3)
INSTRUMENT = (OBSERVATION_KEY, "instrument")  #: [4] the four instrument motor readings
STAGE = (OBSERVATION_KEY, "stage")  #: int64 index of the current suite stage
PRIVILEGED = "privileged"  #: simulator-only state for experts and success checks
#: float32 [D]: the tracked object state a tracker reports (``observation="state"`` modes), in
#: the world frame and in metres like the proprioception; D and the layout are the suite's
#: (``tdhd_rl.envs.tasks.<suite>``: needle midpoint and tips; tissue lesion point, axis, cut
#: target, remaining connections). Tracker noise, dropout and latency are applied already.
TRACKED = (OBSERVATION_KEY, "tracked")
#: bool [1]: whether the tracker's last refresh reported (False: a dropout, TRACKED holds the
#: last report)
TRACKED_VALID = (OBSERVATION_KEY, "tracked_valid")

# -- env outputs ------------------------------------------------------------------------------
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
SUCCESS = "success"  #: ("success", <stage>) bool [*B, 1]: the stage's predicate this step
SAFETY = "safety"  #: ("safety", <flag>) bool: a command was clamped by the safety layer


# -- envs: scripted experts and the hardware env's diagnostics -------------------------------
EXPERT = "expert"  #: root of what the demonstration experts write beside the action
#: the expert's own (unperturbed) action, the label, where PerturbedExpert executes another
EXPERT_ACTION = (EXPERT, "action")
#: bool: whether the expert (not the learned policy) chose the action (PolicyTakeover)
EXPERT_DRIVING = (EXPERT, "driving")
#: root of the hardware env's diagnostics (applied command, clamps per stage and arm, state and
#: frame ages, camera skew, pacing): ("hardware", <name>), with HardwareConfig.diagnostics
HARDWARE = "hardware"
__all__ += ["EXPERT", "EXPERT_ACTION", "EXPERT_DRIVING", "HARDWARE"]

# -- chunk execution -------------------------------------------------------------------------
#: bool [*B]: an env that declares it in its state spec (and echoes it, always True, in its
#: observation spec, so batched envs carry it) renders its cameras only where it is True or the
#: episode ends; the chunk executor sets it True on each env's last requested step only.
RENDER = "render_observation"
EXEC = "exec"  #: root of what the execution layer reports on every outer (chunk) step
EXEC_STEPS = (EXEC, "steps")  #: int64 [*B]: base-env steps executed this chunk (holds included)
EXEC_HELD = (EXEC, "held")  #: int64 [*B]: of which the arm held its last command (inference latency)
EXEC_REQUESTED = (EXEC, "exec_len")  #: int64 [*B]: the length a strategy asked for
EXEC_DIVERGENCE = (EXEC, "divergence")  #: float [*B, H]: the divergence the strategy measured
#: float [*B, H] each: the per-step statistic of the other strategies, reported like the divergence
EXEC_SPREAD = (EXEC, "spread")
EXEC_DENOISING_SPREAD = (EXEC, "denoising_spread")
EXEC_ENSEMBLE_SHIFT = (EXEC, "ensemble_shift")
EXEC_TRACE = (EXEC, "trace")  #: per-step trace [*B, H, ...]: action, reward, valid, success
#: int64 [*B]: of the steps executed, how many ran the previous chunk's actions while this one was
#: computed (``latency="concurrent"``; 0 for an episode's first chunk, which holds instead)
EXEC_CARRIED = (EXEC, "carried")
#: float [*B, H, A] (``latency="concurrent"``): the actions the arm executes from the next
#: observation on if no new chunk replaced them: the chunk being executed, from its next action,
#: in the env's units (its last action repeated past its end; zeros before an episode's first chunk)
EXEC_REMAINING = (EXEC, "remaining")
#: int64 [*B]: how many of EXEC_REMAINING are the chunk's own actions (not the repeated last one)
EXEC_REMAINING_LEN = (EXEC, "remaining_len")
#: int64 [*B]: how many leading steps of the next chunk the arm will execute from EXEC_REMAINING
#: while that chunk is computed (the delay d; 0 before an episode's first chunk)
EXEC_NEXT_CARRY = (EXEC, "next_carry")
__all__ += ["EXEC_CARRIED", "EXEC_NEXT_CARRY", "EXEC_REMAINING", "EXEC_REMAINING_LEN"]

# -- real-time chunking (inpainting guidance of the next chunk) ---------------------------------
RTC = "rtc"  #: root of what the policy's sampler reads to inpaint a chunk against the one running
#: float [*B, H, A]: the guidance target Y, the previous chunk's remaining actions in the policy's
#: normalized (relative) space against the current observation
RTC_TARGET = (RTC, "target")
#: float [*B, H] in [0, 1]: the soft mask W of the guidance (1 on the frozen steps, decaying over
#: the rest of the overlap, 0 beyond it; all 0: no guidance)
RTC_WEIGHTS = (RTC, "weights")
__all__ += ["RTC", "RTC_TARGET", "RTC_WEIGHTS"]


# -- policy internals and training data ------------------------------------------------------
#: root of what the policy computes for itself: the prefix encoder writes it, the sampler (and
#: FlowMatchingLoss) read it, and FlowMatchingPolicy drops it from its output, so none of it
#: rides through env.step, the collectors' batches or a replay buffer.
POLICY = "policy"
KV_CACHE = (POLICY, "prefix_kv")  #: [*B, L, 2, heads, T_p, head_dim]: keys and values of every layer
PREFIX_MASK = (POLICY, "prefix_mask")  #: [*B, T_p] bool: valid prefix tokens
NORM_STATE = (POLICY, "state")  #: [*B, state_dim]: normalized proprioception
POLICY_INTERNALS = (KV_CACHE, PREFIX_MASK, NORM_STATE)  #: what FlowMatchingPolicy drops from its output
#: int64 [*B]: a training sample's index into ``EpisodeDataset.instructions`` (its text is
#: attached at sampling time)
INSTRUCTION_ID = (POLICY, "instruction_id")
#: float [*B, V, K, 2] in [-1, 1]: each view's spatial-softmax keypoints (x, y), written by the
#: prefix encoder only when asked (``keypoints=True``: the localization loss reads them)
KEYPOINTS = (POLICY, "keypoints")
__all__ += ["INSTRUCTION_ID", "KEYPOINTS", "KV_CACHE", "NORM_STATE", "POLICY", "POLICY_INTERNALS", "PREFIX_MASK"]

# -- ground truth stored with demonstrations (training supervision, never a policy input) -------
LABELS = "labels"  #: root of the simulator's ground truth in a demonstration (HDF5 ``/labels``)
#: float [*B, D]: where the suite's objects are, noise-free, in the suite's tracked layout (the
#: needle's midpoint, tip and swage; the lesion and the tissue's points): what the tracker would
#: report without noise, dropouts or latency, recorded at every frame
OBJECT_LABELS = (LABELS, "objects")
__all__ += ["LABELS", "OBJECT_LABELS"]


def camera_key(camera: str) -> tuple[str, str, str]:
    """The RGB image key of ``camera``: ``("observation", "image", camera)``."""
    return (*IMAGE_KEY, camera)


def depth_key(camera: str) -> tuple[str, str, str]:
    """The depth key of ``camera``: ``("observation", "depth", camera)``."""
    return (*DEPTH, camera)


def success_key(stage: str) -> tuple[str, str]:
    """The success key of a stage: ``("success", stage)``."""
    return (SUCCESS, stage)
