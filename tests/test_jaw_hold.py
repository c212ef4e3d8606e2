"""JawClosureHold: a closing jaw command becomes a whole closure of the rate-limited jaw."""
import pytest
import torch
from tensordict import TensorDict

from tdhd_rl import keys
from tdhd_rl.transforms import FixedHorizon, JawClosureHold, execution_stack, gated_policy, hold_closures

OPEN, SHUT = 0.5, 0.0


def _chunk(closing_steps, horizon=8, dims=14, jaw=13):
    chunk = torch.full((horizon, dims), OPEN)
    chunk[:, :6] = torch.arange(horizon * 6, dtype=torch.float32).reshape(horizon, 6)  # other dims: untouched
    for k in closing_steps:
        chunk[k, jaw] = 0.1
    return chunk


def test_hold_closures_extends_each_closing_command_within_the_chunk():
    chunk = _chunk([1, 6])
    held = hold_closures(chunk, [13], steps=3, threshold=0.275, closed=SHUT)
    assert held[:, 13].tolist() == [OPEN, SHUT, SHUT, SHUT, OPEN, OPEN, SHUT, SHUT]  # the last one ends with the chunk
    assert torch.equal(held[:, :13], chunk[:, :13])
    assert chunk[1, 13] == pytest.approx(0.1), "the input chunk is not modified"
    # steps = 1: only the closing commands themselves, set to the closed command
    assert hold_closures(chunk, [13], steps=1, threshold=0.275, closed=SHUT)[:, 13].tolist() == \
        [OPEN, SHUT, OPEN, OPEN, OPEN, OPEN, SHUT, OPEN]
    # no closing command: nothing changes; a batch of chunks [B, K, H, A] works per chunk
    batch = torch.stack([torch.stack([_chunk([]), _chunk([0])])])
    out = hold_closures(batch, [6, 13], steps=2, threshold=0.275, closed=SHUT)
    assert torch.equal(out[0, 0], batch[0, 0])
    assert out[0, 1, :, 13].tolist()[:3] == [SHUT, SHUT, OPEN]


def test_the_transform_counts_what_it_changed_among_the_executed_steps():
    hold = JawClosureHold(4)  # the envs' jaw dims (6, 13), JAW_MIDDLE and JAW_CLOSED
    assert hold.dims == [6, 13] and hold.closed == 0.0 and 0 < hold.threshold < OPEN
    chunk = torch.stack([_chunk([2]), _chunk([])])
    td = TensorDict({keys.CHUNK: chunk, keys.EXEC_LEN: torch.tensor([4, 8])}, [2])
    out = hold(td)
    assert out[keys.CHUNK][0, :, 13].tolist() == [OPEN, OPEN, SHUT, SHUT, SHUT, SHUT, OPEN, OPEN]
    # executed: steps 0-3 of chunk 0 (step 3 turned from open to closed; step 2 was closing) and all 8 of chunk 1
    assert hold.report() == {"steps": 4, "chunks": 2, "executed_steps": 12, "extended_commands": 1}


@pytest.mark.parametrize("kwargs, match", [
    ({"steps": 0}, "jaw_hold steps"),
    ({"steps": 3, "threshold": 0.0, "closed": 0.1}, "must be below the threshold"),
    ({"steps": 3, "dims": []}, "at least one jaw dim"),
])
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        JawClosureHold(**kwargs)


def test_a_chunk_without_the_jaw_dims_is_an_error():
    with pytest.raises(ValueError, match="do not fit a chunk of 6 action dims"):
        JawClosureHold(3)(TensorDict({keys.CHUNK: torch.zeros(1, 8, 6)}, [1]))
    with pytest.raises(KeyError, match="expected the chunk"):
        JawClosureHold(3)(TensorDict({}, [1]))


def _closing_runs(trace_jaw, valid, threshold):
    """Per chunk, the (start, length, executed) of each run of closing commands in its executed steps."""
    runs = []
    for jaw, ok in zip(trace_jaw, valid):
        n = int(ok.sum())
        k = 0
        while k < n:
            if jaw[k] < threshold:
                start = k
                while k < n and jaw[k] < threshold:
                    k += 1
                runs.append((start, k - start, n))
            k += 1
    return runs


def _flickering_policy(**kwargs):
    """The stand-in, its left jaw commanding a one-step closure every fourth step (the mock env's
    jaw: +1 open, -1 closed)."""
    from tdhd_rl.testing import StandInChunkPolicy

    class Flicker(StandInChunkPolicy):
        def forward(self, tensordict):
            tensordict = super().forward(tensordict)
            samples = tensordict.get(keys.SAMPLES)
            samples[..., 6] = torch.where(torch.arange(samples.shape[-2]) % 4 == 1, -1.0, 1.0)
            return tensordict

    return Flicker(**kwargs)


def test_the_execution_stack_executes_whole_closures():
    from torchrl.envs import TransformedEnv

    from tdhd_rl.testing import MockDualArmEnv

    runs = {}
    for hold in (None, JawClosureHold(3, threshold=0.0, closed=-1.0)):
        policy = _flickering_policy(horizon=12, seed=0)
        env = TransformedEnv(MockDualArmEnv(batch_size=[2], seed=0),
                             execution_stack(policy, FixedHorizon(8), trace=True, jaw_hold=hold))
        rollout = env.rollout(12, policy, break_when_any_done=False)
        trace = rollout["next", keys.EXEC_TRACE]
        jaw = trace["action"][..., 6].reshape(-1, 12)
        runs[hold is None] = _closing_runs(jaw, trace["valid"].reshape(-1, 12), 0.0)
        if hold is not None:
            assert hold.chunks == 24 and hold.extended > 0
    assert runs[True] and all(length == 1 for _, length, _ in runs[True])
    # held: each closure 3 steps (steps 1-3, 5-7 of the 8 executed), or to the end of what is executed
    assert runs[False] and all(length == 3 or start + length == executed for start, length, executed in runs[False])
    assert sorted({start for start, _, _ in runs[False]}) == [1, 5]


def test_gated_policy_applies_the_hold_after_the_unnormalizer():
    from tdhd_rl.testing import MockDualArmEnv, StandInChunkPolicy

    env = MockDualArmEnv(batch_size=[1], seed=0)
    td = env.reset()
    plain = gated_policy(StandInChunkPolicy(horizon=12, seed=1), FixedHorizon(12))(td.clone())[keys.CHUNK]
    held = gated_policy(StandInChunkPolicy(horizon=12, seed=1), FixedHorizon(12),
                        jaw_hold=JawClosureHold(30, threshold=0.0, closed=-1.0))(td.clone())[keys.CHUNK]
    expected = hold_closures(plain, [6, 13], steps=30, threshold=0.0, closed=-1.0)
    assert torch.equal(held, expected)
    with pytest.raises(TypeError, match="JawClosureHold"):
        gated_policy(StandInChunkPolicy(horizon=12), FixedHorizon(12), jaw_hold=5)
