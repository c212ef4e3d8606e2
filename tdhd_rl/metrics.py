"""The paper's hierarchical success rates with Wilson intervals.

With stage successes ``S_1 .. S_n`` per trial (in order; e.g. reach, pick, regrasp):

- per-stage rate ``P(S_k)`` counted hierarchically (a stage counts only after the previous ones);
- ``SR_e2e = P(S_1 and ... and S_n)``;
- conditional rates ``P(S_k | S_1 and ... and S_{k-1})`` for ``k >= 2`` (the paper's
  ``SR_Pick|Reach`` and ``SR_Regrasp|Reach&Pick``).

Between runs: :func:`fisher_exact_p` for one difference of rates, :func:`holm_adjust` for a
family of them. And what execution costs beside success: :func:`switch_jerk`, the jerk of the
commanded positions where one chunk hands over to the next against elsewhere.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Rate", "fisher_exact_p", "hierarchical_rates", "holm_adjust", "switch_jerk", "wilson_interval"]


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default); (0, 1) for no trials."""
    if trials < 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials, got {successes} of {trials}.")
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_exact_p(successes_a: int, trials_a: int, successes_b: int, trials_b: int) -> float:
    """Two-sided p-value of Fisher's exact test that two success rates are equal (the 2 x 2 table
    of successes and failures of runs ``a`` and ``b``, treated as independent samples): the
    probability, under the hypergeometric law of the table's margins, of every table at most as
    likely as the observed one (scipy.stats.fisher_exact's rule, relative tolerance 1e-7)."""
    for s, n, name in ((successes_a, trials_a, "a"), (successes_b, trials_b, "b")):
        if n < 0 or not 0 <= s <= n:
            raise ValueError(f"run {name}: need 0 <= successes <= trials, got {s} of {n}.")
    total, successes = trials_a + trials_b, successes_a + successes_b
    if total == 0:
        return 1.0
    lo, hi = max(0, successes - trials_b), min(successes, trials_a)

    def prob(k: int) -> float:  # P(k of run a's trials succeed | the margins)
        return math.comb(trials_a, k) * math.comb(trials_b, successes - k) / math.comb(total, successes)

    observed = prob(successes_a)
    return min(1.0, sum(p for p in map(prob, range(lo, hi + 1)) if p <= observed * (1 + 1e-7)))


def holm_adjust(pvalues) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (Holm 1979), in their order: the
    ``i``-th smallest of ``m`` becomes ``max_{j <= i} min(1, (m - j + 1) p_(j))``. Rejecting where
    the adjusted value is below alpha keeps the chance of any false rejection in the family at
    most alpha, whatever the tests' dependence."""
    ps = [float(p) for p in pvalues]
    for i, p in enumerate(ps):
        if not 0.0 <= p <= 1.0:  # also NaN
            raise ValueError(f"p-value {i} must be in [0, 1], got {p}.")
    m, out, running = len(ps), [0.0] * len(ps), 0.0
    for rank, i in enumerate(sorted(range(m), key=ps.__getitem__)):
        running = max(running, min(1.0, (m - rank) * ps[i]))
        out[i] = running
    return out


def mantel_haenszel(tables) -> dict:
    """Two success rates compared across strata (conditions), pooled: each stratum is
    ``(successes_a, trials_a, successes_b, trials_b)``.

    Returns ``risk_difference`` (the Mantel-Haenszel common difference of a's rate from b's,
    weights ``n_a n_b / N`` per stratum), its ``ci95`` (Wald, with the Greenland-Robins variance
    ``sum w^2 (p_a q_a / n_a + p_b q_b / n_b) / (sum w)^2``, for strata of many trials), ``p``
    (the Cochran-Mantel-Haenszel test that the rates are equal in every stratum, chi-square with
    one degree of freedom, without a continuity correction) and ``strata``. With one stratum
    these are the plain difference, its Wald interval and Pearson's chi-square times (N - 1) / N."""
    tables = [tuple(int(v) for v in t) for t in tables]
    if not tables:
        raise ValueError("mantel_haenszel needs at least one stratum.")
    weight = difference = variance = observed = expected = hypergeometric = 0.0
    for i, (sa, na, sb, nb) in enumerate(tables):
        for s, n, name in ((sa, na, "a"), (sb, nb, "b")):
            if n <= 0 or not 0 <= s <= n:
                raise ValueError(f"stratum {i}, run {name}: need 0 <= successes <= trials and trials > 0, got {s} of {n}.")
        total, successes = na + nb, sa + sb
        pa, pb = sa / na, sb / nb
        w = na * nb / total
        weight += w
        difference += w * (pa - pb)
        variance += w ** 2 * (pa * (1 - pa) / na + pb * (1 - pb) / nb)
        observed += sa
        expected += na * successes / total
        if total > 1:
            hypergeometric += na * nb * successes * (total - successes) / (total ** 2 * (total - 1))
    rd, se = difference / weight, math.sqrt(variance) / weight
    z = 1.959963984540054
    chi2 = (observed - expected) ** 2 / hypergeometric if hypergeometric > 0 else 0.0
    return {"risk_difference": rd, "ci95": (rd - z * se, rd + z * se), "p": math.erfc(math.sqrt(chi2 / 2)),
            "strata": len(tables)}


@dataclass(frozen=True)
class Rate:
    successes: int
    trials: int

    @property
    def value(self) -> float:
        return self.successes / self.trials if self.trials else float("nan")

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.trials)

    def __str__(self) -> str:
        lo, hi = self.interval
        return f"{100 * self.value:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] (n={self.trials})"


def hierarchical_rates(success: np.ndarray, stages: tuple[str, ...]) -> dict[str, Rate]:
    """Rates from a ``[trials, stages]`` bool array of each trial's stage successes."""
    success = np.asarray(success, dtype=bool)
    if success.ndim != 2 or success.shape[1] != len(stages):
        raise ValueError(f"success must be [trials, {len(stages)}], got {success.shape}.")
    reached = np.cumprod(success, axis=1).astype(bool)  # S_1 and ... and S_k
    n = success.shape[0]
    out = {stage: Rate(int(reached[:, k].sum()), n) for k, stage in enumerate(stages)}
    out["e2e"] = Rate(int(reached[:, -1].sum()), n)
    for k in range(1, len(stages)):
        given = reached[:, k - 1]
        out[f"{stages[k]}|{'&'.join(stages[:k])}"] = Rate(int(reached[given, k].sum()), int(given.sum()))
    return out


def switch_jerk(positions: np.ndarray, switches: list[tuple[int, int]], hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Jerk magnitudes of one episode's commanded positions, at chunk switches and elsewhere.

    Args:
        positions: ``[T, P, 3]`` the position targets sent at each control step (``P`` points,
            e.g. both arms' TCPs), in m.
        switches: per chunk after the first, the steps ``(first, last)`` from the last action
            of the previous chunk to the first action of the new one (the held or carried
            steps of inference between them included).
        hz: the control rate.

    Returns:
        ``(at_switch, elsewhere)``: ``|Δ³ x| hz³`` [m/s³] (the largest over the ``P`` points)
        of every window of four consecutive steps, split by whether the window overlaps a
        switch's steps. Episodes shorter than four steps give two empty arrays.
    """
    positions = np.asarray(positions, dtype=float)
    if positions.ndim != 3 or positions.shape[-1] != 3:
        raise ValueError(f"positions must be [T, points, 3], got {positions.shape}.")
    if not hz > 0:
        raise ValueError(f"hz must be > 0, got {hz}.")
    steps = positions.shape[0]
    if steps < 4:
        return np.zeros(0), np.zeros(0)
    third = positions[3:] - 3 * positions[2:-1] + 3 * positions[1:-2] - positions[:-3]  # window t .. t + 3
    jerk = np.linalg.norm(third, axis=-1).max(-1) * hz ** 3
    touches = np.zeros(steps - 3, bool)
    for first, last in switches:
        if not 0 <= first <= last:
            raise ValueError(f"a switch must be 0 <= first <= last, got ({first}, {last}).")
        touches[max(0, first - 3):max(0, min(last + 1, steps - 3))] = True
    return jerk[touches], jerk[~touches]
