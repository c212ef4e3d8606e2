"""batched_execution_env: the executor inside each env gives the rollouts of the flat stack."""
import functools

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from tdhd_rl import keys
from tdhd_rl.testing import MockDualArmEnv, StandInChunkPolicy
from tdhd_rl.transforms import FixedHorizon, TDHDTransform, batched_execution_env, execution_stack

H = 12
GATE = dict(theta_abs=0.5, r_thresh=3.0, s_min=2, s_max=10)
COMPARED = ["observation", ("next", "reward"), ("next", "done"), ("next", "exec")]


def makers(n=2, **kwargs):
    return [functools.partial(MockDualArmEnv, seed=i, max_steps=40, **kwargs) for i in range(n)]


def collect(env, frames=24):
    collector = Collector(env, StandInChunkPolicy(horizon=H, seed=0), frames_per_batch=frames // 2, total_frames=frames,
                          auto_register_policy_transforms=False)
    try:
        return torch.cat([b.select(*COMPARED) for b in collector], -1)
    finally:
        collector.shutdown()


@pytest.mark.parametrize("strategy, options", [
    (lambda: TDHDTransform(**GATE), dict(hold_steps=1)),
    (lambda: FixedHorizon(5), dict(hold_steps=2, latency="concurrent")),
])
def test_same_rollouts_as_the_flat_stack(strategy, options):
    policy = StandInChunkPolicy(horizon=H, seed=0)
    flat = TransformedEnv(SerialEnv(2, makers()), execution_stack(policy, strategy(), **options))
    split = batched_execution_env(makers(), policy, strategy(), **options)
    a, b = collect(flat), collect(split)
    assert a.batch_size == b.batch_size == (2, 12)
    assert int(a["next", "done"].sum()) > 0  # episodes ended (and reset) inside the compared run
    for key in a.keys(True, True):
        torch.testing.assert_close(b[key], a[key], msg=f"{key} differs")


def test_parallel_workers_execute_whole_chunks():
    policy = StandInChunkPolicy(horizon=H, seed=0)
    serial = batched_execution_env(makers(), policy, TDHDTransform(**GATE), hold_steps=1)
    parallel = batched_execution_env(makers(), policy, TDHDTransform(**GATE), hold_steps=1, parallel=True)
    assert isinstance(parallel.base_env, ParallelEnv)
    a, b = collect(serial), collect(parallel)  # the collectors close their envs
    for key in a.keys(True, True):
        torch.testing.assert_close(b[key], a[key], msg=f"{key} differs")


@pytest.mark.parametrize("parallel", [False, True])
def test_specs_and_errors(parallel):
    env = batched_execution_env(makers(), StandInChunkPolicy(horizon=H, seed=0), TDHDTransform(**GATE), parallel=parallel)
    try:
        check_env_specs(env)
        flat = TransformedEnv(SerialEnv(2, makers()), execution_stack(StandInChunkPolicy(horizon=H, seed=0), TDHDTransform(**GATE)))
        assert env.full_action_spec == flat.full_action_spec  # the policy's samples, [2, K, H, 14]
        assert env.full_observation_spec[keys.EXEC_STEPS] == flat.full_observation_spec[keys.EXEC_STEPS]
    finally:
        env.close()
    with pytest.raises(ValueError, match="at least one env maker"):
        batched_execution_env([], StandInChunkPolicy(horizon=H, seed=0), TDHDTransform(**GATE))
    with pytest.raises(ValueError, match="latency must be one of"):
        batched_execution_env(makers(), StandInChunkPolicy(horizon=H, seed=0), TDHDTransform(**GATE), latency="late")
