"""TDHDTransform and FixedHorizon: the gate after a policy, in a model, in a replay buffer."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tdhd_rl import keys
from tdhd_rl.testing import StandInChunkPolicy
from tdhd_rl.transforms import FixedHorizon, TDHDTransform, samples_divergence, select_horizon

GATE = dict(theta_abs=0.3, r_thresh=5.0, s_min=2, s_max=8)


def samples_td(samples):
    return TensorDict({keys.SAMPLES: samples}, batch_size=samples.shape[:-3])


def diverging_pair(batch, H=10, A=14, onset=None):
    """Two chunks equal up to ``onset[b]`` then 1.0 apart per action dim."""
    a1 = torch.randn(*batch, H, A, generator=torch.Generator().manual_seed(0))
    a2 = a1 + 1e-3
    for b, t in enumerate(onset or []):
        a2.view(-1, H, A)[b, t:] += 1.0
    return torch.stack([a1, a2], dim=-3)


class TestTDHDTransform:
    def test_outputs_chunk_exec_len_divergence(self):
        samples = diverging_pair([3], onset=[4, 9, 1])
        td = TDHDTransform(**GATE)(samples_td(samples))
        torch.testing.assert_close(td[keys.CHUNK], samples[:, 0])
        assert td[keys.EXEC_LEN].dtype == torch.int64
        assert td[keys.EXEC_LEN].tolist() == [4, 8, 2]  # onset 9 is past s_max; onset 1 -> s_min
        assert td[keys.DIVERGENCE].shape == (3, 10)
        torch.testing.assert_close(td[keys.DIVERGENCE], (samples[:, 0] - samples[:, 1]).norm(dim=-1))

    def test_matches_the_rule_on_the_divergence(self):
        samples = torch.randn(4, 2, 2, 30, 14, generator=torch.Generator().manual_seed(3)).cumsum(-2) * 0.05
        td = TDHDTransform(**GATE)(samples_td(samples))
        expected = select_horizon((samples[..., 0, :, :] - samples[..., 1, :, :]).norm(dim=-1), **GATE, xi=1e-6)
        assert td[keys.EXEC_LEN].shape == (4, 2)
        assert torch.equal(td[keys.EXEC_LEN], expected)

    def test_more_than_two_samples_use_the_largest_divergence_from_a1(self):
        a1 = torch.zeros(1, 6, 2)
        a2 = a1.clone()
        a2[..., 2, 0] = 0.1
        a3 = a1.clone()
        a3[..., 4, 1] = 0.7
        samples = torch.stack([a1, a2, a3], dim=1)  # [1, 3, 6, 2]
        delta = samples_divergence(samples)
        torch.testing.assert_close(delta, torch.tensor([[0.0, 0.0, 0.1, 0.0, 0.7, 0.0]]))
        td = TDHDTransform(theta_abs=0.5, r_thresh=1e9, s_min=1, s_max=6, num_samples=3)(samples_td(samples))
        assert td[keys.EXEC_LEN].tolist() == [4]

    def test_nan_in_the_perturbed_sample_truncates(self):
        samples = diverging_pair([2])
        samples[0, 1, 3] = float("nan")
        td = TDHDTransform(**GATE)(samples_td(samples))
        assert td[keys.EXEC_LEN].tolist() == [3, 8]

    def test_inside_a_model(self):
        policy = TensorDictSequential(StandInChunkPolicy(horizon=20, seed=0), TDHDTransform(**GATE))
        td = TensorDict(
            {keys.TCP_POSE: torch.zeros(5, 12), (keys.PRIVILEGED, "target"): torch.ones(5, 3) * 0.5},
            batch_size=[5],
        )
        out = policy(td)
        assert out[keys.SAMPLES].shape == (5, 2, 20, 14)
        assert out[keys.EXEC_LEN].shape == (5,)
        assert bool(((out[keys.EXEC_LEN] >= 2) & (out[keys.EXEC_LEN] <= 8)).all())

    def test_as_a_replay_buffer_transform(self):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(16), transform=TDHDTransform(**GATE), batch_size=4)
        rb.extend(samples_td(diverging_pair([16], onset=[3] * 16)))
        batch = rb.sample()
        assert batch[keys.EXEC_LEN].tolist() == [3, 3, 3, 3]

    def test_custom_keys(self):
        gate = TDHDTransform(**GATE, samples_key="s", chunk_key="c", exec_len_key="n", divergence_key="d")
        td = gate(TensorDict({"s": diverging_pair([2], onset=[5, 5])}, [2]))
        assert td["n"].tolist() == [5, 5] and td["c"].shape == (2, 10, 14) and td["d"].shape == (2, 10)

    @pytest.mark.parametrize(
        "kwargs, error, match",
        [
            (dict(s_min=6, s_max=4), ValueError, r"s_min \(6\) must not exceed s_max \(4\)"),
            (dict(theta_abs=-1.0), ValueError, "theta_abs .*-1.0"),
            (dict(r_thresh=-0.5), ValueError, "r_thresh .*-0.5"),
            (dict(xi=0.0), ValueError, "xi .*0.0"),
            (dict(num_samples=1), ValueError, "num_samples must be >= 2, got 1"),
            (dict(s_max=2.5), TypeError, "s_max must be an integer, got 2.5"),
        ],
    )
    def test_constructor_validation(self, kwargs, error, match):
        with pytest.raises(error, match=match):
            TDHDTransform(**{**GATE, **kwargs})

    def test_runtime_validation(self):
        gate = TDHDTransform(**GATE)
        with pytest.raises(ValueError, match="K >= 2 .* got K=1"):
            gate(samples_td(torch.zeros(3, 1, 10, 14)))
        with pytest.raises(ValueError, match=r"s_max \(8\) exceeds the chunk horizon H=5"):
            gate(samples_td(torch.zeros(3, 2, 5, 14)))
        with pytest.raises(ValueError, match=r"\[\*B, K, H, A\]"):
            gate(TensorDict({keys.SAMPLES: torch.zeros(10, 14)}, []))
        with pytest.raises(TypeError, match="floating-point"):
            gate(samples_td(torch.zeros(3, 2, 10, 14, dtype=torch.int64)))
        with pytest.raises(KeyError, match="sampled trajectories"):
            gate(TensorDict({keys.CHUNK: torch.zeros(3, 10, 14)}, [3]))


class TestFixedHorizon:
    def test_constant_length_and_chunk(self):
        samples = torch.randn(4, 1, 30, 14)
        td = FixedHorizon(15)(samples_td(samples))
        assert td[keys.EXEC_LEN].tolist() == [15] * 4
        torch.testing.assert_close(td[keys.CHUNK], samples[:, 0])
        assert bool(td[keys.DIVERGENCE].isnan().all())  # K = 1: not measured

    def test_measures_divergence_with_two_samples(self):
        samples = diverging_pair([2], onset=[3, 3])
        td = FixedHorizon(10, num_samples=2)(samples_td(samples))
        assert td[keys.EXEC_LEN].tolist() == [10, 10]
        assert td[keys.DIVERGENCE][:, 3:].min() > 0.9

    def test_validation(self):
        with pytest.raises(ValueError, match="s must be >= 1, got 0"):
            FixedHorizon(0)
        with pytest.raises(TypeError, match="s must be an integer"):
            FixedHorizon(2.0)
        with pytest.raises(ValueError, match="FixedHorizon s=40 exceeds the chunk horizon H=30"):
            FixedHorizon(40)(samples_td(torch.zeros(2, 1, 30, 14)))
