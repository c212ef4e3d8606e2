"""Scripted experts on privileged state: smooth waypoint motion at the control rate.

One function, :func:`expert_action`, computes the 14-D action of the current stage from the
privileged state (numpy, true units). It is stateless, so it recovers from any state (a missed
grasp reopens and retries). The env uses it during reset to produce the state a subtask starts
from; :func:`make_expert` wraps it as a TensorDict policy that ``env.rollout`` accepts.
Per-episode style parameters (speed, hover height, grasp offset along the needle, handover
height, which side the right arm grasps) are drawn by the env with its seeded generator, so
demonstrations are multimodal where teleoperated ones are, and reproducible.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from tdhd_rl import keys
from tdhd_rl.envs.geometry import quat_rotate, tool_rotvec
from tdhd_rl.envs.scene import tool_orientation

__all__ = ["EXPERT_ACTION", "JAW_CLOSED", "JAW_OPEN", "STYLE", "PerturbedExpert", "PolicyTakeover", "expert_action", "make_expert"]

JAW_OPEN = 0.55
JAW_CLOSED = 0.0
#: layout of ("privileged", "style"), drawn per episode by the env: speed factor, hover height
#: above the grasp point [m], handover height above the pad [m]
STYLE = ("speed", "hover", "handover")
#: TCP height above the wire centre when grasping [m]: the jaw tips stay clear of the pad
GRASP_HEIGHT = 0.0035
_DT = 1.0 / 30.0
_MAX_SPEED = 0.07


def _jaw_quat(side: str, point: np.ndarray, tangent: np.ndarray, current_quat: np.ndarray) -> np.ndarray:
    """Nominal tool axis of the arm, jaw closing axis across the wire."""
    across = np.cross(tangent, [0.0, 0.0, 1.0])
    # the instrument is symmetric under a half turn about its axis: take the closer one
    if np.dot(across, quat_rotate(current_quat, [1.0, 0.0, 0.0])) < 0:
        across = -across
    return tool_orientation(side, float(point[0]), across)


def _toward(current: np.ndarray, goal: np.ndarray, speed: float) -> np.ndarray:
    delta = goal - current
    dist = float(np.linalg.norm(delta))
    # slow down over the last 6 mm for a smooth, precise arrival
    step = min(dist, max(speed * min(1.0, dist / 0.006), 0.008) * _DT)
    return current if dist < 1e-9 else current + delta * (step / dist)


def _approach(priv: dict, side: str, point: np.ndarray, tangent: np.ndarray, close: bool,
              height: float = GRASP_HEIGHT, open_jaw: float = JAW_OPEN):
    """Hover above ``point``, descend with open jaws to ``height`` above it, close when there
    (if ``close``)."""
    tcp, quat, jaw = priv[f"tcp_{side}_pos"], priv[f"tcp_{side}_quat"], priv[f"jaw_{side}"]
    # motion is planned from the current setpoint (as a robot reports it), not the measured
    # pose: stepping from the measurement would integrate the tracking error
    setpoint = priv[f"target_{side}_pos"]
    speed = _MAX_SPEED * float(priv["style"][0])
    hover_z = point[2] + float(priv["style"][1])
    grasp = point + np.array([0.0, 0.0, height])
    goal_quat = _jaw_quat(side, point, tangent, quat)
    xy_err = float(np.linalg.norm(tcp[:2] - grasp[:2]))
    if float(jaw.mean()) < 0.05:  # closed on nothing: open and start over
        return setpoint + np.array([0.0, 0.0, 0.002]), goal_quat, open_jaw
    if xy_err < 0.0008 and tcp[2] < grasp[2] + 0.001:
        return grasp, goal_quat, (JAW_CLOSED if close else open_jaw)
    if xy_err < 0.0015 or (xy_err < 0.003 and tcp[2] < hover_z - 0.004):
        # above the target (or already low and nearly there): descend, correcting sideways
        return _toward(setpoint, grasp, speed * 0.7), goal_quat, open_jaw
    if tcp[2] < hover_z - 0.004:  # too low and off target: up first
        return _toward(setpoint, np.array([setpoint[0], setpoint[1], hover_z]), speed), goal_quat, open_jaw
    return _toward(setpoint, np.array([grasp[0], grasp[1], hover_z]), speed), goal_quat, open_jaw


def _hold(priv: dict, side: str, pos=None, jaw=None):
    return (
        priv[f"target_{side}_pos"] if pos is None else pos,
        priv[f"tcp_{side}_quat"],
        float(priv[f"jaw_{side}"].mean()) if jaw is None else jaw,
    )


def expert_action(priv: dict, stage: str) -> np.ndarray:
    """14-D action for ``stage`` ("reach", "pick" or "regrasp") from the privileged state."""
    speed = _MAX_SPEED * float(priv["style"][0])
    grasped_left, grasped_right = bool(priv["grasped"][0]), bool(priv["grasped"][1])
    surface = float(priv["surface_z"][0])
    right = _hold(priv, "right", jaw=JAW_OPEN)
    if stage in ("reach", "pick"):
        if grasped_left and stage == "pick":
            tcp = priv["target_left_pos"]
            left = _hold(priv, "left", _toward(tcp, np.array([tcp[0], tcp[1], surface + 0.04]), speed), JAW_CLOSED)
        else:
            left = _approach(priv, "left", priv["left_grasp_point"], priv["left_grasp_tangent"], close=stage == "pick")
    elif stage == "regrasp":
        tcp_l = priv["target_left_pos"]
        handover = np.array([0.0, 0.0, surface + float(priv["style"][2])])
        if grasped_left and not grasped_right:
            # present the needle with its tangent along x, so its free end points at the
            # right arm and the two instruments stay apart
            current = priv["tcp_left_quat"]
            across = np.array([0.0, 1.0, 0.0])
            if np.dot(across, quat_rotate(current, [1.0, 0.0, 0.0])) < 0:
                across = -across
            left = (_toward(tcp_l, handover, speed * 0.5), tool_orientation("left", handover[0], across), JAW_CLOSED)
            tangent = priv["left_grasp_tangent"]
            aligned = abs(float(tangent[0])) > 0.97 * float(np.linalg.norm(tangent[:2]))
            held_still = aligned and np.linalg.norm(priv["tcp_left_pos"] - handover) < 0.004
            right = (
                _approach(priv, "right", priv["right_grasp_point"], priv["right_grasp_tangent"], close=True)
                if held_still
                else _hold(priv, "right", jaw=JAW_OPEN)
            )
        elif grasped_right:
            left = _hold(priv, "left", jaw=JAW_OPEN)  # release, stay put
            right = _hold(priv, "right", jaw=JAW_CLOSED)
        else:  # dropped: nothing scripted recovers a needle lying loose; open and wait
            left, right = _hold(priv, "left", jaw=JAW_OPEN), _hold(priv, "right", jaw=JAW_OPEN)
    else:
        raise KeyError(f"no expert for stage {stage!r}")
    out = []
    for pos, quat, jaw in (left, right):
        out.extend([*pos, *tool_rotvec(quat), jaw])
    return np.array(out, dtype=np.float32)


#: every stage an expert knows, by the global id the env reports at ("privileged", "stage_id")
STAGES = ("reach", "pick", "regrasp")
#: the stages of each suite, indexed by ("privileged", "stage_id"); the suite by "suite_id"
SUITES = ("needle", "tissue")
SUITE_STAGES = {"needle": STAGES, "tissue": ("reach", "lift", "resection")}

#: tissue grasp: TCP height relative to the lesion's top centre, and the grasp point's offset
#: from the nodule's centre toward its free end (away from the pedicle the scissors cut)
TISSUE_GRASP_HEIGHT = -0.001
TISSUE_GRASP_OFFSET = 0.002
TISSUE_FINAL_LIFT = 0.026  #: [m] TCP rise over the grasp height once the lesion is severed


def tissue_expert_action(priv: dict, stage: str) -> np.ndarray:
    """14-D action for a tissue ``stage`` ("reach", "lift" or "resection").

    Reach and lift: the left grasper comes down over the nodule (jaws across its width),
    closes, and lifts to the episode's traction height. Resection: the left arm keeps the
    traction; the scissors go to the first remaining connection, open, and close on it
    (the scene cuts what lies between the blades at the closure); a missed cut re-opens and
    closes again; once everything is severed the scissors back off and the left arm lifts the
    lesion clear.
    """
    speed = _MAX_SPEED * float(priv["style"][0])
    lift = float(priv["style"][2])
    axis = priv["lesion_axis"]  # the nodule's long axis: jaws and blades close across it
    grasp_point = priv["grasp_point"]
    grasped = bool(priv["grasped"][0])
    right = _hold(priv, "right", jaw=JAW_OPEN)
    grasp_z = float(grasp_point[2]) + TISSUE_GRASP_HEIGHT
    if stage == "reach" or (not grasped and stage == "lift"):
        left = _approach(priv, "left", grasp_point, axis, close=stage == "lift", height=TISSUE_GRASP_HEIGHT)
    elif stage == "lift":
        tcp = priv["target_left_pos"]
        left = _hold(priv, "left", _toward(tcp, np.array([tcp[0], tcp[1], grasp_z + lift]), speed * 0.5), JAW_CLOSED)
    elif stage == "resection":
        tcp = priv["target_left_pos"]
        remaining = int(priv["connections"][0])
        if not grasped:  # lost the lesion: nothing scripted re-grasps under traction; open and wait
            left = _hold(priv, "left", jaw=JAW_OPEN)
        elif remaining:
            left = _hold(priv, "left", _toward(tcp, np.array([tcp[0], tcp[1], grasp_z + lift]), speed * 0.5), JAW_CLOSED)
        else:
            left = _hold(priv, "left", _toward(tcp, np.array([tcp[0], tcp[1], grasp_z + TISSUE_FINAL_LIFT]), speed * 0.5), JAW_CLOSED)
        right = _cut(priv, axis, speed) if remaining and grasped else _retreat(priv, speed)
    else:
        raise KeyError(f"no tissue expert for stage {stage!r}")
    out = []
    for pos, quat, jaw in (left, right):
        out.extend([*pos, *tool_rotvec(quat), jaw])
    return np.array(out, dtype=np.float32)


def _cut(priv: dict, axis: np.ndarray, speed: float):
    """Scissors to the first remaining connection: there, close if armed, else (re)open."""
    target = priv["cut_target"]
    tcp, setpoint = priv["tcp_right_pos"], priv["target_right_pos"]
    goal_quat = _jaw_quat("right", target, axis, priv["tcp_right_quat"])
    armed = bool(priv["scissors_armed"][0])
    hover_z = float(target[2]) + float(priv["style"][1])
    xy_err = float(np.linalg.norm(tcp[:2] - target[:2]))
    z_err = abs(float(tcp[2] - target[2]))
    blade = float(priv["jaw_right"].mean())
    if armed and blade < 0.5 and xy_err < 0.003 and z_err < 0.003:
        return target, goal_quat, JAW_CLOSED  # a closure under way: finish it
    if xy_err < 0.001 and z_err < 0.001:
        return target, goal_quat, (JAW_CLOSED if armed and blade > 0.5 else JAW_OPEN)
    if xy_err < 0.0015 or (xy_err < 0.008 and z_err < 0.003):
        # above the connection, or beside it at its height (the next one along the pedicle)
        return _toward(setpoint, target, speed * 0.7), goal_quat, JAW_OPEN
    if tcp[2] < hover_z - 0.004:
        return _toward(setpoint, np.array([setpoint[0], setpoint[1], hover_z]), speed), goal_quat, JAW_OPEN
    return _toward(setpoint, np.array([target[0], target[1], hover_z]), speed), goal_quat, JAW_OPEN


def _retreat(priv: dict, speed: float):
    setpoint = priv["target_right_pos"]
    up = np.array([setpoint[0], setpoint[1], max(float(setpoint[2]), float(priv["surface_z"][0]) + 0.05)])
    return _toward(setpoint, up, speed), priv["tcp_right_quat"], JAW_OPEN


def suite_expert_action(priv: dict) -> np.ndarray:
    """The expert action for the suite and stage the privileged state names."""
    suite = SUITES[int(priv.get("suite_id", np.zeros(1)).reshape(-1)[0])]
    stage = SUITE_STAGES[suite][int(np.asarray(priv["stage_id"]).reshape(-1)[0])]
    return expert_action(priv, stage) if suite == "needle" else tissue_expert_action(priv, stage)


class ScriptedExpert(TensorDictModuleBase):
    """TensorDict policy over :func:`expert_action`; reads the ``("privileged", ...)`` entries."""

    def __init__(self, privileged_keys: list[str]):
        super().__init__()
        self.names = [n for n in privileged_keys if n != "stage_id"]
        self.in_keys = [(keys.PRIVILEGED, n) for n in privileged_keys]
        self.out_keys = [keys.ACTION]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if batch else tensordict.unsqueeze(0)
        priv_all = flat.get(keys.PRIVILEGED).cpu()
        actions = []
        for i in range(flat.shape[0]):
            priv = {n: priv_all[i].get(n).numpy() for n in self.names}
            priv["stage_id"] = priv_all[i].get("stage_id").numpy()
            actions.append(suite_expert_action(priv))
        action = torch.as_tensor(np.stack(actions)).reshape(*batch, 14)
        tensordict.set(keys.ACTION, action.to(tensordict.device) if tensordict.device else action)
        return tensordict


def make_expert(env) -> ScriptedExpert:
    """The scripted expert for ``env``: a task env built with ``privileged=True``, alone or
    batched (``SerialEnv``, ``ParallelEnv``). ``env.rollout(n, make_expert(env))`` runs it."""
    spec = env.full_observation_spec
    if keys.PRIVILEGED not in spec.keys():
        raise ValueError(
            "make_expert needs the privileged state: build the env with make_env(name, privileged=True)."
        )
    return ScriptedExpert(list(spec[keys.PRIVILEGED].keys()))


#: where :class:`PerturbedExpert` keeps the expert's own (unperturbed) action: the label
EXPERT_ACTION = ("expert", "action")
#: written by :class:`PolicyTakeover`: whether the expert (not the learned policy) chose the action
EXPERT_DRIVING = ("expert", "driving")


class PerturbedExpert(TensorDictModuleBase):
    """Demonstrations with recoveries (DART, Laskey et al. 2017, in its impulse form): the env
    executes the expert's action with, now and then, a one-step offset of an open-jawed arm's
    TCP target, and the expert's own action is kept at ``("expert", "action")`` as the label.

    The expert plans from the setpoint, so after an offset it steers back: the recorded
    episode shows states off the expert's path with the actions that correct them, which a
    policy trained on clean demonstrations never sees. Offsets: each step, with probability
    ``rate`` per arm whose jaw is commanded open, ``N(0, scale)`` sideways and ``|N(0, scale)|``
    upward (never into the pad); arms holding something are left alone; during the first
    ``start_steps`` steps of an episode every open-jawed arm is offset (a subtask then also
    starts off the point its predecessor's expert left, as it does after a policy's reach).
    The env's safety filter limits each jump as it limits any command. Use one instance per
    episode (it counts steps from its construction).
    """

    def __init__(self, expert: ScriptedExpert, *, rate: float, scale: float, seed: int, start_steps: int = 0):
        super().__init__()
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"perturbation rate must be in [0, 1], got {rate!r}.")
        if not scale >= 0.0:
            raise ValueError(f"perturbation scale must be non-negative [m], got {scale!r}.")
        if isinstance(start_steps, bool) or not isinstance(start_steps, int) or start_steps < 0:
            raise ValueError(f"start_steps must be a non-negative integer, got {start_steps!r}.")
        self.expert, self.rate, self.scale, self.start_steps = expert, float(rate), float(scale), start_steps
        self.steps = 0
        self.rng = np.random.default_rng(seed)
        self.in_keys = list(expert.in_keys)
        self.out_keys = [keys.ACTION, EXPERT_ACTION]
        self.count = 0  #: offsets applied so far

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.expert(tensordict)
        label = tensordict.get(keys.ACTION)
        applied = label.clone()
        flat = applied.reshape(-1, 14)
        rate = 1.0 if self.steps < self.start_steps else self.rate
        self.steps += 1
        for row in flat:
            for arm in range(2):
                if float(row[7 * arm + 6]) > 0.5 * JAW_OPEN and self.rng.random() < rate:
                    offset = self.rng.normal(0.0, self.scale, 3)
                    offset[2] = abs(offset[2])
                    row[7 * arm: 7 * arm + 3] += torch.as_tensor(offset, dtype=row.dtype)
                    self.count += 1
        tensordict.set(EXPERT_ACTION, label)
        tensordict.set(keys.ACTION, flat.reshape(label.shape))
        return tensordict


class PolicyTakeover(TensorDictModuleBase):
    """Demonstrations that start where a learned policy goes (DAgger-style expert takeover).

    For its first ``takeover_step`` steps a learned chunk policy drives the env, executing the
    first ``execute`` actions of each chunk it predicts, as a fixed horizon would; from then on
    the scripted expert does, and it recovers from wherever the policy left the instruments
    (it is stateless). Keeping the rollout from ``takeover_step`` on gives a demonstration whose
    first state is one the policy reaches by itself (down beside the needle, a jaw closed on
    nothing...) and whose actions are the expert's: the states clean demonstrations never show,
    with the actions that get out of them (Ross et al. 2011 relabel such states; the expert
    here can also act from them, so the labels are whole expert chunks).

    Args:
        expert: the :class:`ScriptedExpert` of the env.
        chunk_policy: a callable from the env's tensordict to one with ``keys.CHUNK``
            ``[H, 14]`` in the env's units (absolute TCP targets), e.g.
            ``lambda td: policy.unnormalizer()(policy(td))``.
        takeover_step: steps the learned policy drives before the expert takes over (>= 0).
        execute: actions executed per predicted chunk (>= 1).

    Each step it writes ``("expert", "driving")``: whether the expert produced that action.
    Use one instance per episode (it counts steps from its construction).
    """

    def __init__(self, expert: ScriptedExpert, chunk_policy, *, takeover_step: int, execute: int):
        super().__init__()
        for name, value, low in (("takeover_step", takeover_step, 0), ("execute", execute, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}.")
        self.expert, self.chunk_policy = expert, chunk_policy
        self.takeover_step, self.execute = takeover_step, execute
        self.steps = 0
        self._queue: list[torch.Tensor] = []
        self.in_keys = list(expert.in_keys)
        self.out_keys = [keys.ACTION, EXPERT_DRIVING]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            raise ValueError(f"PolicyTakeover runs one unbatched env; got batch size {tuple(tensordict.batch_size)}.")
        driving = self.steps >= self.takeover_step
        self.steps += 1
        if driving:
            tensordict = self.expert(tensordict)
        else:
            if not self._queue:
                with torch.no_grad():
                    chunk = self.chunk_policy(tensordict.clone()).get(keys.CHUNK)
                self._queue = list(chunk[: self.execute])
            tensordict.set(keys.ACTION, self._queue.pop(0).to(torch.float32))
        tensordict.set(EXPERT_DRIVING, torch.tensor(driving))
        return tensordict
