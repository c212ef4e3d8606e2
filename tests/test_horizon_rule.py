"""The TDHD rule (DESIGN.md): hand-computed cases, a naive reference, and its input checks."""
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from tdhd_rl.transforms import calibrate_thresholds, select_horizon, trajectory_divergence

RULE = dict(theta_abs=0.5, r_thresh=3.0, s_min=2, s_max=6, xi=1e-6)


def naive_select(delta, *, theta_abs, r_thresh, s_min, s_max, xi):
    """The rule written as the paper states it, one chunk at a time."""
    s_hat = s_max
    for i in range(len(delta)):
        if i >= s_max:
            break
        d = delta[i]
        unstable = not math.isfinite(d)
        if i >= 1 and not unstable:
            prev = delta[i - 1]
            unstable = d > theta_abs or d / (prev + xi) > r_thresh
        if unstable:
            s_hat = i
            break
    return max(s_min, min(s_hat, s_max))


def rule(delta, **overrides):
    return select_horizon(torch.tensor(delta, dtype=torch.float64), **{**RULE, **overrides})


class TestHandComputed:
    def test_all_stable_gives_s_max(self):
        assert rule([0.1, 0.11, 0.12, 0.13, 0.14, 0.15, 0.16, 0.17]).item() == 6

    def test_abs_fires_at_step_one(self):
        # delta_1 = 0.6 > 0.5 and the ratio 0.6/0.4 is below 3: only the absolute rule fires.
        assert rule([0.4, 0.6, 0.1, 0.1, 0.1, 0.1, 0.1], s_min=1).item() == 1

    def test_ratio_jump_fires_before_abs(self):
        # step 2 jumps x4 (> 3) while still below theta_abs; abs would fire only at step 4.
        assert rule([0.02, 0.025, 0.1, 0.2, 0.6, 0.7, 0.8]).item() == 2

    def test_s_min_clamp(self):
        assert rule([0.1, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9], s_min=3).item() == 3

    def test_step_zero_is_never_tested_by_the_thresholds(self):
        # delta_0 above theta_abs does not fire: the rules start at i = 1.
        assert rule([5.0, 5.1, 5.2, 5.3, 5.4, 5.5, 5.6], theta_abs=6.0, s_min=1).item() == 6

    def test_s_max_below_horizon_ignores_later_steps(self):
        delta = [0.1] * 6 + [9.0, 9.0]  # explodes at step 6 = s_max: not a reason to stop earlier
        assert rule(delta).item() == 6
        assert rule(delta, s_max=8).item() == 6  # with s_max = H the explosion at 6 counts

    def test_fire_exactly_at_threshold_is_stable(self):
        # strict inequalities: delta_i == theta_abs is stable
        assert rule([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5], r_thresh=10.0).item() == 6

    def test_xi_prevents_division_by_zero(self):
        # delta_{i-1} = 0: the ratio is delta_i / xi; a zero over zero stays stable.
        assert rule([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).item() == 6
        assert rule([0.0, 0.0, 1e-7, 0.0, 0.0, 0.0, 0.0], s_min=1).item() == 6  # 1e-7/1e-6 = 0.1
        assert rule([0.0, 0.0, 1e-5, 0.0, 0.0, 0.0, 0.0], s_min=1).item() == 2  # 1e-5/1e-6 = 10

    def test_nan_and_inf_are_unstable_at_their_step(self):
        assert rule([0.1, 0.1, 0.1, float("nan"), 0.1, 0.1, 0.1]).item() == 3
        assert rule([0.1, 0.1, 0.1, 0.1, float("inf"), 0.1, 0.1]).item() == 4
        # a NaN at step 0 leaves nothing trustworthy: s_hat = 0, so s* = s_min
        assert rule([float("nan"), 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]).item() == 2
        # a NaN past s_max does not matter
        assert rule([0.1] * 7 + [float("nan")]).item() == 6

    def test_inf_threshold_disables_a_rule(self):
        delta = [0.01, 0.1, 0.2, 0.3, 0.9, 0.9, 0.9]
        assert rule(delta).item() == 2  # ratio x10 at step 1 (s_min = 2)
        assert rule(delta, r_thresh=math.inf).item() == 4  # abs at step 4
        assert rule(delta, r_thresh=math.inf, theta_abs=math.inf).item() == 6

    def test_vectorized_over_leading_dims(self):
        delta = torch.tensor(
            [[[0.1] * 8, [0.1, 0.1, 0.9, 0.1, 0.1, 0.1, 0.1, 0.1]],
             [[0.1, 0.1, 0.1, 0.1, 0.1, 0.9, 0.1, 0.1], [0.1, 0.1, 0.1, 0.1, 0.9, 0.9, 0.9, 0.9]]]
        )
        out = select_horizon(delta, **RULE)
        assert out.dtype == torch.int64 and out.shape == (2, 2)
        assert out.tolist() == [[6, 2], [5, 4]]

    def test_integer_divergence_is_accepted(self):
        assert select_horizon(torch.zeros(3, 8, dtype=torch.int64), **RULE).tolist() == [6, 6, 6]


@settings(max_examples=300, deadline=None)
@given(
    data=st.lists(
        st.one_of(
            st.floats(0.0, 2.0, allow_nan=False),
            st.sampled_from([0.0, float("nan"), float("inf")]),
        ),
        min_size=1,
        max_size=12,
    ),
    theta=st.floats(0.0, 2.0) | st.just(math.inf),
    ratio=st.floats(0.0, 10.0) | st.just(math.inf),
    s_min=st.integers(1, 12),
    span=st.integers(0, 11),
    xi=st.sampled_from([1e-6, 1e-3, 0.1]),
)
def test_matches_naive_reference(data, theta, ratio, s_min, span, xi):
    H = len(data)
    s_min = min(s_min, H)
    s_max = min(s_min + span, H)
    params = dict(theta_abs=theta, r_thresh=ratio, s_min=s_min, s_max=s_max, xi=xi)
    got = select_horizon(torch.tensor(data, dtype=torch.float64), **params).item()
    assert got == naive_select(data, **params)


@settings(max_examples=50, deadline=None)
@given(batch=st.lists(st.integers(1, 4), min_size=0, max_size=3), H=st.integers(2, 10), seed=st.integers(0, 2**16))
def test_batched_equals_per_chunk(batch, H, seed):
    g = torch.Generator().manual_seed(seed)
    delta = torch.rand(*batch, H, generator=g, dtype=torch.float64).cumsum(-1) * 0.3
    params = dict(theta_abs=0.8, r_thresh=1.5, s_min=1, s_max=H, xi=1e-6)
    out = select_horizon(delta, **params)
    assert out.shape == tuple(batch)
    flat = delta.reshape(-1, H)
    expected = [naive_select(row.tolist(), **params) for row in flat]
    assert out.reshape(-1).tolist() == expected
    assert bool(((out >= 1) & (out <= H)).all())


class TestBadInput:
    @pytest.mark.parametrize(
        "overrides, match",
        [
            (dict(s_min=5, s_max=3), r"s_min \(5\) must not exceed s_max \(3\)"),
            (dict(s_min=0), r"s_min must be >= 1 .*got 0"),
            (dict(theta_abs=-0.1), r"theta_abs .* got -0.1"),
            (dict(r_thresh=-2.0), r"r_thresh .* got -2.0"),
            (dict(theta_abs=float("nan")), r"theta_abs .* got nan"),
            (dict(xi=0.0), r"xi must be a small positive finite constant, got 0.0"),
            (dict(xi=-1e-6), r"xi .* got -1e-06"),
            (dict(s_max=9), r"s_max \(9\) exceeds the chunk horizon H=8"),
        ],
    )
    def test_value_errors_name_the_value(self, overrides, match):
        with pytest.raises(ValueError, match=match):
            select_horizon(torch.zeros(8), **{**RULE, **overrides})

    @pytest.mark.parametrize("overrides", [dict(s_min=1.5), dict(s_max="6"), dict(theta_abs="0.5"), dict(s_min=True)])
    def test_type_errors(self, overrides):
        with pytest.raises(TypeError):
            select_horizon(torch.zeros(8), **{**RULE, **overrides})

    def test_negative_divergence(self):
        with pytest.raises(ValueError, match="non-negative"):
            select_horizon(torch.tensor([0.1, -0.2, 0.1, 0.1, 0.1, 0.1, 0.1]), **RULE)

    def test_scalar_divergence(self):
        with pytest.raises(ValueError, match=r"\[\.\.\., H\]"):
            select_horizon(torch.tensor(0.3), **RULE)


class TestTrajectoryDivergence:
    def test_per_step_l2_over_action_dim(self):
        a = torch.zeros(2, 4, 3)
        b = torch.zeros(2, 4, 3)
        b[0, 1] = torch.tensor([3.0, 4.0, 0.0])
        b[1, 3] = torch.tensor([1.0, 1.0, 1.0])
        out = trajectory_divergence(a, b)
        assert out.shape == (2, 4)
        torch.testing.assert_close(out, torch.tensor([[0.0, 5.0, 0.0, 0.0], [0.0, 0.0, 0.0, math.sqrt(3)]]))

    def test_symmetric(self):
        g = torch.Generator().manual_seed(0)
        a, b = torch.randn(5, 7, 14, generator=g), torch.randn(5, 7, 14, generator=g)
        torch.testing.assert_close(trajectory_divergence(a, b), trajectory_divergence(b, a))

    def test_shape_mismatch(self):
        with pytest.raises(ValueError, match=r"same shape, got \(2, 4, 3\) and \(2, 5, 3\)"):
            trajectory_divergence(torch.zeros(2, 4, 3), torch.zeros(2, 5, 3))

    def test_needs_action_dim(self):
        with pytest.raises(ValueError, match=r"\[\.\.\., H, A\]"):
            trajectory_divergence(torch.zeros(4), torch.zeros(4))


class TestCalibration:
    def test_quantiles_of_measured_values(self):
        g = torch.Generator().manual_seed(0)
        delta = torch.rand(2000, 10, generator=g, dtype=torch.float64).cumsum(-1) * 0.1
        th = calibrate_thresholds(delta, s_max=8, quantile=0.9)
        cur = delta[:, 1:8]
        assert (cur > th["theta_abs"]).double().mean().item() == pytest.approx(0.1, abs=0.01)
        ratio = cur / (delta[:, :7] + 1e-6)
        assert (ratio > th["r_thresh"]).double().mean().item() == pytest.approx(0.1, abs=0.01)

    def test_calibrated_thresholds_fire_less_with_higher_quantile(self):
        g = torch.Generator().manual_seed(1)
        delta = torch.rand(500, 30, generator=g).cumsum(-1) * 0.05
        mean_len = []
        for q in (0.5, 0.9, 0.99):
            th = calibrate_thresholds(delta, s_max=25, quantile=q)
            mean_len.append(select_horizon(delta, **th, s_min=1, s_max=25).float().mean().item())
        assert mean_len[0] < mean_len[1] < mean_len[2]

    @pytest.mark.parametrize("kwargs, match", [(dict(quantile=0.0), "quantile"), (dict(s_max=1), "s_max"), (dict(s_max=11), "s_max")])
    def test_bad_arguments(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            calibrate_thresholds(torch.rand(4, 10), **{"s_max": 5, **kwargs})
