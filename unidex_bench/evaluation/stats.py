"""Success-rate statistics."""

from __future__ import annotations

import math


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval (default 95%) of a binomial proportion; (0, 1) for no trials."""
    if trials <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in [0, trials]; got {successes} of {trials}")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_exact_test(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar test on paired trials: ``only_a`` pairs where only A succeeded, ``only_b``
    where only B did. The p-value of the discordant split under "A and B succeed equally often"
    (a binomial test at 1/2, scipy); 1.0 when no pair is discordant."""
    from scipy.stats import binomtest

    n = only_a + only_b
    if n == 0:
        return 1.0
    return float(binomtest(only_a, n, 0.5).pvalue)


def paired_difference_interval(only_a: int, only_b: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """A 95% interval (default) for A's success rate minus B's on ``trials`` paired trials, of which A alone
    succeeded in ``only_a`` and B alone in ``only_b``: Bonett and Price's (2012) adjusted Wald interval
    (one pseudo-pair added to each discordant cell), clipped to [-1, 1]."""
    if trials <= 0:
        return -1.0, 1.0
    if only_a < 0 or only_b < 0 or only_a + only_b > trials:
        raise ValueError(f"discordant pairs must be non-negative and at most the trials; got {only_a}, {only_b} of {trials}")
    pa, pb = (only_a + 1) / (trials + 2), (only_b + 1) / (trials + 2)
    half = z * math.sqrt(max(0.0, pa + pb - (pa - pb) ** 2) / (trials + 2))
    return max(-1.0, pa - pb - half), min(1.0, pa - pb + half)


def holm_adjusted(pvalues: list[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (in the order given): reject at level alpha
    where the adjusted p is below alpha; controls the family-wise error rate under any dependence."""
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    adjusted, running = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        adjusted[i] = running
    return adjusted


def _reject_given_discordant(max_discordant: int, share_a: float, alpha: float):
    """For d = 0..max_discordant discordant pairs, the probability that ``paired_exact_test`` rejects with A
    ahead when each discordant pair is A's with probability ``share_a``."""
    import numpy as np
    from scipy.stats import binom

    d = np.arange(max_discordant + 1)
    # the test at 1/2 is symmetric: its two-sided p for k > d/2 is 2 P(X >= k); the smallest such k with
    # p < alpha is the critical count (a count past d: none rejects)
    k = np.maximum(binom.isf(alpha / 2, d, 0.5) + 1, np.floor(d / 2) + 1)
    k = np.where(2 * binom.sf(k - 1, d, 0.5) < alpha, k, k + 1)
    return binom.sf(k - 1, d, share_a)


def paired_exact_power(p_only_a: float, p_only_b: float, trials: int, alpha: float = 0.05) -> float:
    """The probability that ``paired_exact_test`` on ``trials`` paired trials finds A better (p < alpha,
    A ahead) when each pair is A-only with probability ``p_only_a`` and B-only with ``p_only_b``: exact,
    over the number of discordant pairs D ~ Binomial(trials, p_only_a + p_only_b) and A's share of them."""
    discordant = p_only_a + p_only_b
    if trials <= 0 or discordant <= 0:
        return 0.0
    return _power(_reject_given_discordant(trials, p_only_a / discordant, alpha), trials, discordant)


def _power(reject, trials: int, discordant: float) -> float:
    """The power on ``trials`` pairs, each discordant with probability ``discordant``, from ``reject`` (the
    rejection probability given d discordant pairs, d = 0..trials at least)."""
    import numpy as np
    from scipy.stats import binom

    return float(np.sum(binom.pmf(np.arange(trials + 1), trials, discordant) * reject[: trials + 1]))


def discordant_split(rate_a: float, rate_b: float, discordance: float | None = None) -> tuple[float, float]:
    """(P(only A succeeds), P(only B succeeds)) on a pair when A succeeds at ``rate_a`` and B at ``rate_b``;
    ``discordance``: the share of pairs on which exactly one succeeds, None taking A and B as independent
    given the trial, rate_a (1 - rate_b) + rate_b (1 - rate_a)."""
    gap = rate_a - rate_b
    psi = rate_a * (1 - rate_b) + rate_b * (1 - rate_a) if discordance is None else discordance
    if not abs(gap) <= psi <= 1:
        raise ValueError(f"the discordance {psi} must lie between the gap {abs(gap)} and 1")
    return (psi + gap) / 2, (psi - gap) / 2


def pairs_for_power(rate_a: float, rate_b: float, power: float = 0.8, alpha: float = 0.05,
                    discordance: float | None = None, limit: int = 100_000) -> int | None:
    """The fewest paired trials at which ``paired_exact_power`` reaches ``power`` when A succeeds at
    ``rate_a`` and B at ``rate_b`` (A ahead). ``discordance``: the share of pairs on which exactly one
    succeeds; None takes A and B as independent given the trial, rate_a (1 - rate_b) + rate_b (1 - rate_a),
    the most discordance those rates allow short of negative correlation, so the count is conservative
    for policies that fail on the same hard trials. None when ``limit`` trials do not reach it."""
    if not rate_a > rate_b:
        raise ValueError(f"A must be ahead of B to plan a test of A > B; got {rate_a} and {rate_b}")
    p_only_a, p_only_b = discordant_split(rate_a, rate_b, discordance)
    psi = p_only_a + p_only_b
    # The exact power is not monotone in n (a discrete test), so every n is tried from 1: the first that
    # reaches the goal is the fewest. The rejection probability given d discordant pairs does not depend
    # on n, so it is computed once, over blocks that grow as the search goes on.
    reject, n, size = None, 1, 1024
    while n <= limit:
        if reject is None or len(reject) <= n:
            size = min(max(size, 2 * n), limit)
            reject = _reject_given_discordant(size, p_only_a / psi, alpha)
        if _power(reject, n, psi) >= power:
            return n
        n += 1
    return None
