"""ChunkExecutor and the strategies in an env stack: TorchRL's transform checklist."""
import functools

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import Compose, ParallelEnv, RewardSum, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.envs.utils import check_env_specs

from tdhd_rl import keys
from tdhd_rl.testing import MockDualArmEnv, StandInChunkPolicy
from tdhd_rl.transforms import ChunkExecutor, FixedHorizon, TDHDTransform

H = 12
GATE = dict(theta_abs=0.5, r_thresh=3.0, s_min=2, s_max=10)


def mock(seed=0, **kwargs):
    return MockDualArmEnv(seed=seed, **kwargs)


def batched(cls, n=3, **kwargs):
    return cls(n, [functools.partial(mock, seed=i, **kwargs) for i in range(n)])


def executor_env(base, *transforms, trace=True):
    return TransformedEnv(base, Compose(ChunkExecutor(horizon=H, trace=trace), *transforms))


def random_chunk(batch, seed=0, scale=0.3):
    return (torch.rand(*batch, H, 14, generator=torch.Generator().manual_seed(seed)) * 2 - 1) * scale


def run_reference(seed, chunk, n):
    """Step a fresh single mock env by hand with the first ``n`` actions of ``chunk``."""
    env = mock(seed=seed)
    td = env.reset()
    reward = 0.0
    for i in range(n):
        td["action"] = chunk[i]
        td = env.step(td)
        reward += td["next", "reward"].item()
        done = td["next", "done"].item()
        td = env.step_mdp(td)
        if done:
            return td, reward, i + 1
    return td, reward, n


@pytest.mark.parametrize("backend", ["serial", "parallel"])
def test_batched_envs_execute_their_own_lengths(backend):
    cls = SerialEnv if backend == "serial" else ParallelEnv
    env = executor_env(batched(cls))
    try:
        td = env.reset()
        chunk = random_chunk([3])
        exec_len = torch.tensor([1, 5, 12])
        td[keys.CHUNK], td[keys.EXEC_LEN] = chunk, exec_len
        out = env.step(td)["next"]
        assert out[keys.EXEC_STEPS].tolist() == [1, 5, 12]
        trace = out[keys.EXEC_TRACE]
        assert trace["valid"].sum(-1).tolist() == [1, 5, 12]
        for b, n in enumerate(exec_len.tolist()):
            ref, reward, steps = run_reference(b, chunk[b], n)
            torch.testing.assert_close(out[keys.TCP_POSE][b], ref[keys.TCP_POSE])
            torch.testing.assert_close(trace["action"][b, :n], chunk[b, :n])
            assert bool((trace["action"][b, n:] == 0).all())
            assert out["reward"][b].item() == reward
    finally:
        env.close()


def test_single_unbatched_env_matches_manual_stepping():
    env = executor_env(mock(seed=4))
    td = env.reset()
    chunk = random_chunk([])
    td[keys.CHUNK], td[keys.EXEC_LEN] = chunk, torch.tensor(7)
    out = env.step(td)["next"]
    ref, _, _ = run_reference(4, chunk, 7)
    assert out[keys.EXEC_STEPS].item() == 7
    torch.testing.assert_close(out[keys.TCP_POSE], ref[keys.TCP_POSE])
    torch.testing.assert_close(out[keys.STATE], ref[keys.STATE])


def test_vectorized_env_honours_partial_steps():
    base = mock(batch_size=[3])
    env = executor_env(base)
    td = env.reset()
    start = td[keys.TCP_POSE].clone()
    chunk = start.unsqueeze(1).expand(3, H, 12).clone()
    chunk = torch.cat([chunk[..., :6], torch.ones(3, H, 1), chunk[..., 6:], torch.ones(3, H, 1)], -1)
    chunk[..., 0] += 0.01 * torch.arange(1, H + 1)  # the left TCP creeps along x by 0.01 per step
    td[keys.CHUNK], td[keys.EXEC_LEN] = chunk, torch.tensor([2, 6, 9])
    out = env.step(td)["next"]
    torch.testing.assert_close(out[keys.TCP_POSE][:, 0] - start[:, 0], torch.tensor([0.02, 0.06, 0.09]))
    assert base._steps.tolist() == [2, 6, 9]


def test_stops_each_env_on_its_own_done_and_ors_success():
    base = mock(batch_size=[2], success_tol=0.1)
    env = executor_env(base)
    td = env.reset()
    # env 0 starts next to its target: the plan reaches and grasps it within the chunk.
    base._tcp[0, 0:3] = base._target[0] + torch.tensor([0.12, 0.0, 0.0])
    chunk = StandInChunkPolicy(horizon=H, speed=0.05).plan(base._tcp, base._target)
    chunk[1] = 0.0  # env 1 goes to the centre, far from its target
    td[keys.CHUNK], td[keys.EXEC_LEN] = chunk, torch.tensor([12, 12])
    out = env.step(td)["next"]
    steps = out[keys.EXEC_STEPS].tolist()
    assert steps[1] == 12 and 1 <= steps[0] < 12
    assert out["terminated"].squeeze(-1).tolist() == [True, False]
    assert out[keys.success_key("grasp")].squeeze(-1).tolist() == [True, False]
    assert out["reward"].squeeze(-1).tolist() == [1.0, 0.0]
    assert base._steps.tolist() == [steps[0], 12]
    # the trace shows exactly one grasp success for env 0, at its last executed step
    grasp = out[(*keys.EXEC_TRACE, "success", "grasp")][0].squeeze(-1)
    assert grasp.nonzero().flatten().tolist() == [steps[0] - 1]


def test_success_is_ored_over_the_executed_steps():
    base = mock(batch_size=[1], success_tol=0.1)
    env = executor_env(base)
    td = env.reset()
    target = base._target[0].clone()
    tcp = td[keys.TCP_POSE][0]
    # a chunk that sits on the target (jaws open) then leaves it: reach only mid-chunk
    chunk = torch.cat([tcp[:6], torch.ones(1), tcp[6:], torch.ones(1)]).repeat(H, 1)
    chunk[:, 0:3] = target
    chunk[8:, 0:3] = target + torch.tensor([0.0, 0.0, 0.9])
    base._tcp[0, 0:3] = target  # start on it
    td[keys.CHUNK], td[keys.EXEC_LEN] = chunk.unsqueeze(0), torch.tensor([12])
    out = env.step(td)["next"]
    reach = out[(*keys.EXEC_TRACE, "success", "reach")][0].squeeze(-1)
    assert bool(reach[0]) and not bool(reach[-1])
    assert out[keys.success_key("reach")].item() is True


def test_renders_only_on_the_last_executed_step():
    base = mock(batch_size=[3])
    env = executor_env(base)
    td = env.reset()
    assert base.render_count.tolist() == [1, 1, 1]
    td[keys.CHUNK], td[keys.EXEC_LEN] = random_chunk([3], scale=0.05), torch.tensor([3, 7, 12])
    td = env.step(td)
    assert base.render_count.tolist() == [2, 2, 2]
    assert base._steps.tolist() == [3, 7, 12]
    # the observation came from the last step: a fresh render equals it
    frame = td["next", keys.camera_key(keys.EXTERIOR)].clone()
    base._render(torch.ones(3, dtype=torch.bool))
    torch.testing.assert_close(base._rgb[:, 0], frame)
    assert keys.RENDER not in env.full_state_spec.keys(True, True)


def test_env_without_render_flag_and_with_root_success_still_works():
    # torchrl's own VLA toy env: reward -||a|| per step, a root "success" entry, no render flag
    env = TransformedEnv(ToyVLAEnv(action_dim=4, batch_size=[2], seed=0), ChunkExecutor(horizon=H, trace=True))
    check_env_specs(env)
    td = env.reset()
    chunk = torch.full((2, H, 4), 0.5)
    td[keys.CHUNK], td[keys.EXEC_LEN] = chunk, torch.tensor([3, 10])
    out = env.step(td)["next"]
    torch.testing.assert_close(out["reward"].squeeze(-1), torch.tensor([-3.0, -10.0]))  # ||a|| = 1
    assert out[keys.EXEC_STEPS].tolist() == [3, 10]


@pytest.mark.parametrize("trace", [False, True])
@pytest.mark.parametrize(
    "strategy",
    [None, lambda: TDHDTransform(**GATE), lambda: FixedHorizon(6), lambda: FixedHorizon(6, num_samples=2)],
    ids=["executor-only", "tdhd", "fixed", "fixed-k2"],
)
def test_check_env_specs_vectorized(strategy, trace):
    transforms = [] if strategy is None else [strategy()]
    env = executor_env(mock(batch_size=[4], max_steps=30), *transforms, trace=trace)
    check_env_specs(env, seed=0)


@pytest.mark.parametrize("backend", ["serial", "parallel"])
def test_check_env_specs_batched(backend):
    cls = SerialEnv if backend == "serial" else ParallelEnv
    env = executor_env(batched(cls, max_steps=30), TDHDTransform(**GATE))
    try:
        check_env_specs(env, seed=0)
    finally:
        env.close()


def counted_mock(seed):
    return TransformedEnv(mock(seed=seed, max_steps=1000, success_tol=1e-4), StepCounter())


def test_compose_with_other_transforms():
    # A StepCounter inside each sub-env counts env steps (a masked sub-env is not stepped at
    # all); a StepCounter above the executor counts chunks; RewardSum above sums chunk rewards.
    base = SerialEnv(2, [functools.partial(counted_mock, i) for i in range(2)])
    env = TransformedEnv(
        base,
        Compose(ChunkExecutor(horizon=H), TDHDTransform(**GATE), StepCounter(step_count_key="chunks"), RewardSum()),
    )
    check_env_specs(env, seed=0)
    policy = StandInChunkPolicy(horizon=H, seed=1, rate_range=(0.35, 1.0))
    rollout = env.rollout(4, policy, break_when_any_done=False)
    steps = rollout["next", keys.EXEC_STEPS]
    assert steps.unique().numel() > 1
    assert torch.equal(rollout["next", "step_count"].squeeze(-1), steps.cumsum(-1))
    assert rollout["next", "chunks"].squeeze(-1).tolist() == [[1, 2, 3, 4]] * 2
    assert "episode_reward" in rollout["next"].keys()
    env.close()


def test_tdhd_on_the_env_side_reports_in_next():
    env = executor_env(mock(batch_size=[3], max_steps=1000, success_tol=1e-4), TDHDTransform(**GATE))
    assert env.full_action_spec[keys.SAMPLES].shape == (3, 2, H, 14)
    policy = StandInChunkPolicy(horizon=H, seed=0, rate_range=(0.35, 1.0))
    rollout = env.rollout(6, policy, break_when_any_done=False)
    requested = rollout["next", keys.EXEC_REQUESTED]
    assert bool(((requested >= 2) & (requested <= 10)).all())
    assert requested.unique().numel() > 1  # the length varies from chunk to chunk
    assert torch.equal(rollout["next", keys.EXEC_STEPS], requested)  # nothing ended early
    assert rollout["next", keys.EXEC_DIVERGENCE].shape == (3, 6, H)


def test_inverse_call_alone():
    gate = TDHDTransform(**GATE)
    td = StandInChunkPolicy(horizon=H, seed=0)(
        mock(batch_size=[2]).reset()
    )
    out = gate.inv(td)
    assert out[keys.EXEC_LEN].shape == (2,) and out[keys.EXEC_REQUESTED].shape == (2,)
    assert keys.EXEC_LEN not in td.keys(True, True)  # inv works on a copy


def test_gate_after_the_policy_executor_in_the_env():
    env = executor_env(mock(batch_size=[2], max_steps=1000, success_tol=1e-4))
    policy = TensorDictSequential(StandInChunkPolicy(horizon=H, seed=0), TDHDTransform(**GATE))
    rollout = env.rollout(3, policy, break_when_any_done=False)
    assert torch.equal(rollout["next", keys.EXEC_STEPS], rollout[keys.EXEC_LEN])


def test_collector_run():
    env = executor_env(batched(SerialEnv, max_steps=60), TDHDTransform(**GATE))
    collector = Collector(
        env,
        StandInChunkPolicy(horizon=H, seed=0),
        frames_per_batch=12,
        total_frames=24,
        auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch.batch_size == (3, 4)
        steps = batch["next", keys.EXEC_STEPS]
        assert bool(((steps >= 1) & (steps <= batch["next", keys.EXEC_REQUESTED])).all())


class TestBadInput:
    def setup_method(self):
        self.base = mock(batch_size=[2])
        self.env = executor_env(self.base)
        self.td = self.env.reset()

    def step(self, chunk, exec_len):
        self.td[keys.CHUNK], self.td[keys.EXEC_LEN] = chunk, exec_len
        return self.env.step(self.td)

    def assert_nothing_reached_the_env(self):
        assert self.base._steps.tolist() == [0, 0]

    @pytest.mark.parametrize(
        "chunk, exec_len, error, match",
        [
            (torch.zeros(2, H - 1, 14), torch.tensor([3, 3]), ValueError, r"must be shaped \(2, 12, 14\).*got \(2, 11, 14\)"),
            (torch.zeros(2, H, 13), torch.tensor([3, 3]), ValueError, r"got \(2, 12, 13\)"),
            (torch.zeros(2, H, 14), torch.tensor([0, 3]), ValueError, r"\[1, H=12\], got \[0, 3\]"),
            (torch.zeros(2, H, 14), torch.tensor([3, 13]), ValueError, r"\[1, H=12\], got \[3, 13\]"),
            (torch.zeros(2, H, 14), torch.tensor([3.0, 3.0]), TypeError, "integer tensor"),
            (torch.zeros(2, H, 14), torch.tensor([[3], [3]]), ValueError, r"one length per env"),
        ],
    )
    def test_rejected_before_the_env(self, chunk, exec_len, error, match):
        with pytest.raises(error, match=match):
            self.step(chunk, exec_len)
        self.assert_nothing_reached_the_env()

    def test_nan_among_executed_steps(self):
        chunk = torch.zeros(2, H, 14)
        chunk[1, 4, 2] = float("nan")
        with pytest.raises(ValueError, match=r"non-finite .* \[\(1, 4\)\]"):
            self.step(chunk, torch.tensor([3, 5]))
        self.assert_nothing_reached_the_env()

    def test_nan_past_the_executed_steps_is_never_sent(self):
        chunk = torch.zeros(2, H, 14)
        chunk[1, 5:] = float("nan")
        out = self.step(chunk, torch.tensor([3, 5]))
        assert out["next", keys.EXEC_STEPS].tolist() == [3, 5]

    def test_missing_exec_len(self):
        self.td[keys.CHUNK] = torch.zeros(2, H, 14)
        with pytest.raises(KeyError, match="exec_len"):
            self.env.step(self.td)
        self.assert_nothing_reached_the_env()

    def test_nan_samples_through_the_gate(self):
        env = executor_env(self.base, TDHDTransform(**GATE))
        td = env.reset()
        samples = torch.zeros(2, 2, H, 14)
        samples[0, 0, 0] = float("nan")  # the primary trajectory's first action
        td[keys.SAMPLES] = samples
        with pytest.raises(ValueError, match="non-finite"):
            env.step(td)
        self.assert_nothing_reached_the_env()

    def test_constructor(self):
        with pytest.raises(ValueError, match="horizon must be >= 1, got 0"):
            ChunkExecutor(horizon=0)
        with pytest.raises(TypeError, match="horizon must be an integer"):
            ChunkExecutor(horizon=2.5)

    def test_strategy_without_executor(self):
        with pytest.raises(KeyError, match="ChunkExecutor"):
            TransformedEnv(mock(), TDHDTransform(**GATE)).full_action_spec


def test_render_counts_inside_serial_env():
    raw = batched(SerialEnv, n=2)
    td = raw.reset()
    for _ in range(3):  # without the executor every step renders
        td["action"] = torch.zeros(2, 14)
        td = raw.step_mdp(raw.step(td))
    assert [e.render_count.item() for e in raw._envs] == [4, 4]
    raw.close()
    env = executor_env(batched(SerialEnv, n=2))
    td = env.reset()
    td[keys.CHUNK], td[keys.EXEC_LEN] = random_chunk([2], scale=0.05), torch.tensor([4, 9])
    env.step(td)
    assert [e.render_count.item() for e in env.base_env._envs] == [2, 2]
    assert [e._steps.item() for e in env.base_env._envs] == [4, 9]
    env.close()


def test_hold_steps_model_inference_latency():
    base = mock(batch_size=[2], max_steps=1000, success_tol=1e-4)
    env = TransformedEnv(base, ChunkExecutor(horizon=H, hold_steps=3, trace=True))
    check_env_specs(env, seed=0)
    td = env.reset()
    first = random_chunk([2], seed=1, scale=0.2)
    td[keys.CHUNK], td[keys.EXEC_LEN] = first, torch.tensor([4, 6])
    td = env.step(td)
    out = td["next"]
    assert out[keys.EXEC_STEPS].tolist() == [7, 9] and out[keys.EXEC_HELD].tolist() == [3, 3]
    assert base._steps.tolist() == [7, 9]
    trace = out[keys.EXEC_TRACE, "action"]
    # the first chunk of an episode holds its own first action
    torch.testing.assert_close(trace[:, :3], first[:, :1].expand(2, 3, 14))
    torch.testing.assert_close(trace[0, 3:7], first[0, :4])
    # the next chunk holds the last command actually sent: a[3] for env 0, a[5] for env 1
    td = env.step_mdp(td)
    second = random_chunk([2], seed=2, scale=0.2)
    td[keys.CHUNK], td[keys.EXEC_LEN] = second, torch.tensor([2, 2])
    trace = env.step(td)["next", keys.EXEC_TRACE, "action"]
    torch.testing.assert_close(trace[0, :3], first[0, 3].expand(3, 14))
    torch.testing.assert_close(trace[1, :3], first[1, 5].expand(3, 14))
    with pytest.raises(ValueError, match="hold_steps must be >= 0, got -1"):
        ChunkExecutor(horizon=H, hold_steps=-1)


def test_last_command_is_a_buffer_that_moves_with_the_env():
    base = mock(batch_size=[2], max_steps=1000)
    executor = ChunkExecutor(horizon=H, hold_steps=2)
    env = TransformedEnv(base, executor)
    td = env.reset()
    td[keys.CHUNK], td[keys.EXEC_LEN] = random_chunk([2], seed=1, scale=0.2), torch.tensor([3, 5])
    env.step(td)
    # registered buffers (episode state, so not in the state_dict), not plain attributes
    assert {"_last_action", "_has_last"} <= set(dict(executor.named_buffers()))
    assert "_last_action" not in executor.state_dict()
    last = executor._last_action.clone()
    executor.to(torch.float64)  # what env.to(device) does to a buffer, on a CPU-only machine
    assert executor._last_action.dtype == torch.float64 and executor._has_last.dtype == torch.bool
    torch.testing.assert_close(executor._last_action, last.double())
    executor.to("meta")
    assert executor._last_action.device.type == "meta" and executor._has_last.device.type == "meta"
