"""Success rates with their uncertainty: a handful of episodes says little, and the table
must show how little."""

from __future__ import annotations

from scipy.stats import binomtest


def wilson_interval(successes: int, episodes: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a success rate (it stays inside 0..1 and is sound at
    0 or n successes, where the normal approximation collapses to a point)."""
    if episodes < 1 or not 0 <= successes <= episodes:
        raise ValueError(f"a success rate needs 0 <= successes <= episodes >= 1, got {successes}/{episodes}")
    ci = binomtest(successes, episodes).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)
