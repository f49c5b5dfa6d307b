"""Quadrature rules for the IG path integral, and the nested rule that estimates its own error.

IG of a frame is ``(x - b) * integral_0^1 grad F(b + a (x - b)) da``. The engine's default rule
is captum's Gauss-Legendre. For the VO networks here the integrand is not smooth: every ReLU and
LSTM gate that switches along the path puts a kink or a jump into each pixel's gradient, so the
error of any n-point rule falls about as 1/n, irregularly (benchmarks/ig_bench.py measures it),
and higher-order rules buy little. What pays is to reuse every evaluation and to know the error:

:class:`NestedMidpoint` is the midpoint rule in u on levels of ``base * 3**k`` points, with the
path parametrised as ``a = u**power`` (more points near the baseline, where the gradient
switches most). Each level's points contain the previous level's (the midpoint of a cell is the
midpoint of the middle third of it), so refining adds ``2/3`` of the new level's evaluations and
never recomputes. With an error that falls as 1/n and behaves like noise from level to level,
the difference between two levels is sqrt(1 + 3**2) times the finer level's error, hence the
estimate ``|I_k - I_(k-1)| / sqrt(10)``; benchmarks/ig_bench.py checks it against float64 IG.

It is an estimate, not a bound (benchmarks/tolerance_safety.py measures it against exact IG of
random ReLU networks). Every boundary of a level's cells is a boundary of the next level's, so
a gradient jump close to one leaves the error of the levels that do not resolve it the same:
where few units switch along the path, two levels can agree while both are off, and no factor
on the estimate helps. Where many switch, the errors behave as assumed and a factor of a few
(``AttributionSettings.tolerance_safety``) covers the spread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: the rules ``AttributionSettings.rule`` names (``fitted``: :mod:`avo_xai.attribution.placement`)
RULES = ("gausslegendre", "nested", "fitted")


@dataclass(frozen=True)
class NestedMidpoint:
    """Midpoint rule in u with ``a = u**power`` on nested levels of ``base * 3**k`` points."""

    base: int = 4
    power: float = 1.5

    #: error of level k from its difference to level k-1 (relative L2 of the maps)
    estimate_factor: float = 1.0 / math.sqrt(10.0)

    def __post_init__(self) -> None:
        if self.base < 1 or not self.power > 0:
            raise ValueError(f"NestedMidpoint needs base >= 1 and power > 0, got {self.base}, {self.power}")

    @property
    def name(self) -> str:
        return f"nested-midpoint(base={self.base}, power={self.power:g})"

    def level_size(self, level: int) -> int:
        return self.base * 3 ** level

    def level_for(self, points: int) -> int:
        """The first level with at least ``points`` points."""
        level = 0
        while self.level_size(level) < points:
            level += 1
        return level

    def nodes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The n-point rule on [0, 1]: path positions ``a`` and the weights of n * integral
        (``power * u**(power - 1)``; divide the sum by n)."""
        u = (np.arange(n) + 0.5) / n
        return u ** self.power, self.power * u ** (self.power - 1.0)

    def new_nodes(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        """The nodes of ``level`` that the level before does not have (all of level 0)."""
        a, w = self.nodes(self.level_size(level))
        if level == 0:
            return a, w
        keep = np.arange(len(a)) % 3 != 1  # index 3j + 1 is the coarse level's node j
        return a[keep], w[keep]

    def estimate(self, fine: np.ndarray, coarse: np.ndarray) -> float:
        """The relative L2 error of ``fine`` (level k) from the level before."""
        norm = float(np.linalg.norm(fine))
        return self.estimate_factor * float(np.linalg.norm(fine - coarse)) / max(norm, 1e-30)


def rule_for(name: str):
    """The rule object behind a name of :data:`RULES` (None: captum's Gauss-Legendre; the fitted
    placement is the model's, :meth:`SequenceExplainer.rule_identity
    <avo_xai.attribution.engine.SequenceExplainer.rule_identity>` names it)."""
    if name == "gausslegendre":
        return None
    if name == "nested":
        return NestedMidpoint()
    if name == "fitted":
        raise ValueError("the fitted placement belongs to a model: the engine fits or loads it")
    raise ValueError(f"unknown quadrature rule {name!r}; rules: {', '.join(RULES)}")


def rule_identity(name: str) -> str | None:
    """What a cache key records of a rule: its name and points (None: the default rule, whose
    keys predate the choice; for ``fitted`` the engine adds the placement's digest)."""
    if name == "fitted":
        return "fitted-placement"
    rule = rule_for(name)
    return None if rule is None else rule.name


def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """captum's Gauss-Legendre rule on [0, 1]: positions and weights (summing to 1)."""
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (x + 1.0), 0.5 * w


__all__ = ["RULES", "NestedMidpoint", "gauss_legendre", "rule_for", "rule_identity"]
