"""Scripted experts on privileged state, as TensorDict policies.

Each suite's expert (:meth:`Suite.expert_action <tdhd_rl.envs.tasks.suite.Suite.expert_action>`:
the needle's :func:`~tdhd_rl.envs.tasks.needle.expert_action`, the tissue's
:func:`~tdhd_rl.envs.tasks.tissue.tissue_expert_action`) computes the 14-D action of the
current stage from the privileged state (numpy, true units), with smooth waypoint motion at the
control rate (:mod:`tdhd_rl.envs.tasks.motion`). It is stateless, so it recovers from any state
(a missed grasp reopens and retries). The env uses it during reset to produce the state a
subtask starts from; :func:`make_expert` wraps it as a TensorDict policy that ``env.rollout``
accepts. Per-episode style parameters (speed, hover height, grasp offset along the needle,
handover or traction height, which side the right arm grasps; the names of
``("privileged", "style")`` are the suite's ``style``) are drawn by the env with its seeded
generator, so demonstrations are multimodal where teleoperated ones are, and reproducible.

>>> from tdhd_rl.envs import make_env, make_expert
>>> env = make_env("needle_reach", privileged=True, seed=0)   # doctest: +SKIP
>>> rollout = env.rollout(150, make_expert(env))   # doctest: +SKIP
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from tdhd_rl import keys
from tdhd_rl.envs.tasks import SUITES
from tdhd_rl.envs.tasks.motion import JAW_CLOSED, JAW_OPEN
from tdhd_rl.envs.tasks.needle import expert_action

__all__ = [
    "JAW_CLOSED", "JAW_OPEN", "PerturbedExpert", "PolicyTakeover", "ScriptedExpert", "expert_action", "make_expert",
    "suite_expert_action",
]


def suite_expert_action(priv: dict) -> np.ndarray:
    """The expert action for the suite and stage the privileged state names (``suite_id``,
    ``stage_id``: indices in :data:`~tdhd_rl.envs.tasks.SUITES` and in the suite's stages)."""
    suite = list(SUITES.values())[int(priv.get("suite_id", np.zeros(1)).reshape(-1)[0])]
    stage = suite.stages[int(np.asarray(priv["stage_id"]).reshape(-1)[0])]
    return suite.expert_action(priv, stage)


class ScriptedExpert(TensorDictModuleBase):
    """TensorDict policy over the suites' experts (:func:`suite_expert_action`); reads the
    ``("privileged", ...)`` entries."""

    def __init__(self, privileged_keys: list[str]):
        super().__init__()
        self.names = [n for n in privileged_keys if n != "stage_id"]
        self.in_keys = [(keys.PRIVILEGED, n) for n in privileged_keys]
        self.out_keys = [keys.ACTION]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        priv_all = tensordict.get(keys.PRIVILEGED)
        n_envs = batch.numel()
        arrays = {}  # one [n_envs, ...] array per entry (no per-env tensordict indexing)
        for n in [*self.names, "stage_id"]:
            t = priv_all.get(n)
            arrays[n] = t.reshape(n_envs, *t.shape[len(batch):]).cpu().numpy()
        actions = [suite_expert_action({n: a[i] for n, a in arrays.items()}) for i in range(n_envs)]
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
        self.out_keys = [keys.ACTION, keys.EXPERT_ACTION]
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
        tensordict.set(keys.EXPERT_ACTION, label)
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
        self.out_keys = [keys.ACTION, keys.EXPERT_DRIVING]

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
        tensordict.set(keys.EXPERT_DRIVING, torch.tensor(driving))
        return tensordict
