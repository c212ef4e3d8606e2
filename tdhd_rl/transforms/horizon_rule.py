"""The Trajectory Divergence Horizon Decision rule, as pure tensor functions.

Given two action chunks integrated from nearby noises through the same flow ODE, the step-wise
divergence ``delta_i = ||A1_i - A2_i||_2`` measures how sensitive step ``i`` is to the initial
noise. The executed length is the first step where either stopping rule fires::

    i_abs = min{ i >= 1 : delta_i > theta_abs }
    i_rat = min{ i >= 1 : delta_i / (delta_{i-1} + xi) > r_thresh }
    s_hat = min(i_abs, i_rat)              (s_max when neither fires for 1 <= i < s_max)
    s*    = max(s_min, min(s_hat, s_max))

Step ``s_hat`` is the first *unstable* step, so it is not executed: ``s*`` counts the leading
actions of A1 that are. A non-finite divergence (NaN or inf) counts as unstable at its own step,
step 0 included (then ``s_hat = 0`` and ``s* = s_min``).
"""
from __future__ import annotations

import math
from numbers import Real

import torch

from tdhd_rl._validation import check_int

__all__ = [
    "calibrate_thresholds",
    "select_horizon",
    "trajectory_divergence",
    "validate_rule_parameters",
]


def trajectory_divergence(chunk_a: torch.Tensor, chunk_b: torch.Tensor) -> torch.Tensor:
    """Per-step L2 distance between two action chunks.

    Args:
        chunk_a: ``[..., H, A]`` action chunk (the primary trajectory A1).
        chunk_b: ``[..., H, A]`` action chunk of the same shape (A2).

    Returns:
        ``[..., H]`` tensor with ``delta_i = ||chunk_a[..., i, :] - chunk_b[..., i, :]||_2``.

    Examples:
        >>> import torch
        >>> a = torch.zeros(2, 3, 4)
        >>> b = torch.zeros(2, 3, 4); b[:, 2] = 1.0
        >>> trajectory_divergence(a, b)
        tensor([[0., 0., 2.],
                [0., 0., 2.]])
    """
    if chunk_a.shape != chunk_b.shape:
        raise ValueError(
            f"trajectory_divergence needs chunks of the same shape, got {tuple(chunk_a.shape)} "
            f"and {tuple(chunk_b.shape)}."
        )
    if chunk_a.ndim < 2:
        raise ValueError(
            f"trajectory_divergence needs chunks shaped [..., H, A], got {tuple(chunk_a.shape)}."
        )
    if not (chunk_a.is_floating_point() and chunk_b.is_floating_point()):
        raise TypeError(
            f"trajectory_divergence needs floating-point chunks, got {chunk_a.dtype} and "
            f"{chunk_b.dtype}."
        )
    return torch.linalg.vector_norm(chunk_a - chunk_b, dim=-1)


def _check_threshold(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{name} must be a real number, got {value!r}.")
    value = float(value)
    if math.isnan(value) or value < 0:
        raise ValueError(f"{name} must be a non-negative number (inf disables the rule), got {value!r}.")
    return value


def validate_rule_parameters(
    *, theta_abs, r_thresh, s_min, s_max, xi
) -> tuple[float, float, int, int, float]:
    """Check the TDHD parameters and return them as ``(theta_abs, r_thresh, s_min, s_max, xi)``.

    Raises a ``ValueError`` (or ``TypeError`` for a wrong type) naming the offending value.
    """
    theta_abs = _check_threshold("theta_abs", theta_abs)
    r_thresh = _check_threshold("r_thresh", r_thresh)
    xi = _check_threshold("xi", xi)
    if not 0.0 < xi < math.inf:
        raise ValueError(f"xi must be a small positive finite constant, got {xi!r}.")
    s_min = check_int("s_min", s_min)
    s_max = check_int("s_max", s_max)
    if s_min < 1:
        raise ValueError(f"s_min must be >= 1 (at least one action per chunk), got {s_min}.")
    if s_min > s_max:
        raise ValueError(f"s_min ({s_min}) must not exceed s_max ({s_max}).")
    return theta_abs, r_thresh, s_min, s_max, xi


def select_horizon(
    divergence: torch.Tensor,
    *,
    theta_abs: float,
    r_thresh: float,
    s_min: int,
    s_max: int,
    xi: float = 1e-6,
) -> torch.Tensor:
    """Executed length ``s*`` per chunk from its step-wise divergence (the TDHD rule).

    Vectorized over any leading dims; no Python loop over envs.

    Args:
        divergence: ``[..., H]`` non-negative step-wise divergence (see
            :func:`trajectory_divergence`). NaN or inf marks its step unstable.

    Keyword Args:
        theta_abs: absolute threshold; step ``i >= 1`` is unstable when ``delta_i > theta_abs``.
            ``inf`` disables the rule.
        r_thresh: ratio (jump) threshold; step ``i >= 1`` is unstable when
            ``delta_i / (delta_{i-1} + xi) > r_thresh``. ``inf`` disables the rule.
        s_min: smallest executed length (>= 1).
        s_max: largest executed length (``s_min <= s_max <= H``).
        xi: small positive constant that keeps the ratio finite when ``delta_{i-1} = 0``.

    Returns:
        int64 tensor of shape ``divergence.shape[:-1]`` with values in ``[s_min, s_max]``.

    Examples:
        >>> import torch
        >>> delta = torch.tensor([[0.01, 0.02, 0.03, 0.50, 0.60],   # abs fires at i=3
        ...                       [0.01, 0.02, 0.03, 0.04, 0.05],   # stable -> s_max
        ...                       [0.01, 0.20, 0.21, 0.22, 0.23]])  # jump x20 at i=1 -> s_min
        >>> select_horizon(delta, theta_abs=0.3, r_thresh=5.0, s_min=2, s_max=4)
        tensor([3, 4, 2])
    """
    theta_abs, r_thresh, s_min, s_max, xi = validate_rule_parameters(
        theta_abs=theta_abs, r_thresh=r_thresh, s_min=s_min, s_max=s_max, xi=xi
    )
    if not isinstance(divergence, torch.Tensor):
        raise TypeError(f"divergence must be a torch.Tensor, got {type(divergence).__name__}.")
    if divergence.ndim < 1 or divergence.shape[-1] < 1:
        raise ValueError(
            f"divergence must be shaped [..., H] with H >= 1, got {tuple(divergence.shape)}."
        )
    horizon = divergence.shape[-1]
    if s_max > horizon:
        raise ValueError(
            f"s_max ({s_max}) exceeds the chunk horizon H={horizon} of the divergence."
        )
    delta = divergence if divergence.is_floating_point() else divergence.float()
    finite = torch.isfinite(delta)
    if bool((delta[finite] < 0).any()):
        raise ValueError("divergence must be non-negative (it is a norm); got negative values.")

    unstable = ~finite
    if horizon > 1:
        cur, prev = delta[..., 1:], delta[..., :-1]
        jump = cur / (prev + xi) > r_thresh
        unstable[..., 1:] |= (cur > theta_abs) | jump
    # Only steps below s_max can shorten the chunk: s_hat is clamped to s_max anyway.
    unstable[..., s_max:] = False
    fired = unstable.any(dim=-1)
    # argmax returns the first maximal index: the earliest unstable step.
    first = unstable.to(torch.uint8).argmax(dim=-1)
    s_hat = torch.where(fired, first, torch.full_like(first, s_max))
    return s_hat.clamp(min=s_min, max=s_max).to(torch.int64)


def calibrate_thresholds(
    divergence: torch.Tensor,
    *,
    s_max: int,
    quantile: float = 0.95,
    xi: float = 1e-6,
) -> dict[str, float]:
    """Thresholds under which a fraction ``1 - quantile`` of steps would fire each rule.

    The paper gives no values for ``theta_abs`` and ``r_thresh``: their scale depends on the
    policy, the noise scale ``eps`` and the action normalization. Run the policy with ``K = 2`` on
    held-out observations (e.g. the test split of the demonstrations), stack the divergences it
    writes at ``("vla_action", "divergence")`` and pass them here.

    Args:
        divergence: ``[N, H]`` (or ``[..., H]``) divergences measured on held-out data.

    Keyword Args:
        s_max: only steps ``1 <= i < s_max`` are considered (the rule ignores later ones).
        quantile: in ``(0, 1]``; the returned thresholds are this quantile of the measured
            values, so each rule alone fires on about ``1 - quantile`` of the steps.
        xi: the ratio rule's constant.

    Returns:
        ``{"theta_abs": ..., "r_thresh": ...}``, ready for :class:`~tdhd_rl.transforms.TDHDTransform`.

    Examples:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> delta = torch.rand(100, 10, generator=g).cumsum(-1)
        >>> sorted(calibrate_thresholds(delta, s_max=8))
        ['r_thresh', 'theta_abs']
    """
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must be in (0, 1], got {quantile!r}.")
    if divergence.ndim < 1 or divergence.shape[-1] < 2:
        raise ValueError(
            f"calibration needs divergences shaped [..., H] with H >= 2, got {tuple(divergence.shape)}."
        )
    if not 2 <= s_max <= divergence.shape[-1]:
        raise ValueError(
            f"s_max must be in [2, H={divergence.shape[-1]}] for calibration, got {s_max}."
        )
    delta = divergence.detach().float().reshape(-1, divergence.shape[-1])
    cur = delta[:, 1:s_max]
    ratio = cur / (delta[:, : s_max - 1] + xi)
    cur, ratio = cur[torch.isfinite(cur)], ratio[torch.isfinite(ratio)]
    if cur.numel() == 0:
        raise ValueError("calibration got no finite divergence values.")
    return {
        "theta_abs": float(torch.quantile(cur, quantile)),
        "r_thresh": float(torch.quantile(ratio, quantile)),
    }
