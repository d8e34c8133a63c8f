"""When to switch from PS pretraining to per-agent adapters: `--switch-step auto`.

The paper switches "once the shared policy shows competent yet non-plateaued performance". Made
concrete, the auto rule looks only at the greedy evaluations of phase 1 (eval return on MaMuJoCo,
win rate on combat maps), `(s_1, v_1), ..., (s_k, v_k)`, and decides after each one. For each
j >= window, a least-squares line through the last `window` evals up to j gives

    level_j = the line's value at s_j      (the metric with the eval noise smoothed out)
    slope_j = the line's slope, per env step
    gain_j  = level_j - v_1                (progress over the first eval, about the untrained policy)

and the rule switches after eval k when s_k >= min_fraction * budget and both

    competent:  gain_k > 0 and gain_k >= share * max_{j<=k} gain_j     (risen, and near its best so far)
    slowing:    slope_k <= slope_fraction * max_{j<=k} slope_j, with that peak slope > 0

hold, or in any case at the first eval at or past max_fraction * budget, so the adapters keep some
budget (the budget is a run's --total-timesteps; for `benchmarks/reproduce.py`, the cell's budget).
"Slowing" means learning has dropped to a fraction of its fastest pace: past the steep part of the
curve, before it goes flat. On a logistic learning curve, a slope at half its peak is where
the curve stands at 85% of its final level; the fitted slope lags by about (window - 1) / 2 evals.

The defaults (share 0.8, slope fraction 0.5, window 4, between 10% and 70% of the budget) are a
first guess checked on synthetic curves (tests/test_switch.py), not tuned. `auto` is not the
scripts' default. The switch grid of `benchmarks/reproduce.py` (MAPPO, 3 seeds, IQM of the score)
measured, at switches of 10 / 30 / 50 / 70% and auto: 2s3z at 200k 0.23 / 0.62 / 0.80 / 0.85 / 0.77,
walker3x2 at 300k 419 / 579 / 501 / 404 / 581. No fixed fraction is best on both envs (70% on
2s3z, 30% on walker3x2), and auto's IQM is within 9% of the best on each, where the steadiest fixed
fraction (50%) is 14% below on walker3x2. But auto is below the best fixed fraction on 2s3z (P =
0.44 [0.00, 1.00]), every interval is wide at 3 seeds, and neither grid ran at the scripts' default
budgets (500k combat, 1M MaMuJoCo), where a default has to be measured.

The rule is a function of the evals alone, so a run that switches online and a runner that stops a
PS run eval by eval and asks `first_switch` switch at the same step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AutoSwitch:
    share: float = 0.8
    """competent: the smoothed gain is at least this share of its best so far"""
    slope_fraction: float = 0.5
    """slowing: the recent slope is at most this fraction of the steepest slope so far"""
    window: int = 4
    """evals in each least-squares line"""
    min_fraction: float = 0.1
    """never switch before this fraction of the budget"""
    max_fraction: float = 0.7
    """switch at the first eval at or past this fraction of the budget in any case"""

    def fires(self, steps: Sequence[float], values: Sequence[float], budget: int) -> bool:
        """Whether to switch after the last of these evals (env steps, metric), with `budget` env steps."""
        if len(steps) == 0:
            return False
        if steps[-1] >= self.max_fraction * budget:
            return True
        if steps[-1] < self.min_fraction * budget or len(steps) < self.window:
            return False
        s = np.asarray(steps, dtype=np.float64)
        v = np.asarray(values, dtype=np.float64)
        ends = range(self.window, len(s) + 1)  # each line fits evals end - window .. end - 1
        fits = [np.polyfit(s[end - self.window : end], v[end - self.window : end], 1) for end in ends]
        slopes = np.array([slope for slope, _ in fits])
        levels = np.array([slope * s[end - 1] + intercept for (slope, intercept), end in zip(fits, ends, strict=True)])
        gains = levels - v[0]
        competent = gains[-1] > 0 and gains[-1] >= self.share * gains.max()
        slowing = slopes.max() > 0 and slopes[-1] <= self.slope_fraction * slopes.max()
        return bool(competent and slowing)

    def first_switch(self, steps: Sequence[float], values: Sequence[float], budget: int) -> float | None:
        """The step of the first eval after which the rule fires, or None (not yet)."""
        for k in range(1, len(steps) + 1):
            if self.fires(steps[:k], values[:k], budget):
                return steps[k - 1]
        return None


AUTO_SWITCH = AutoSwitch()


def switch_metric(result: dict[str, float]) -> float:
    """The metric the rule watches in an eval result: the win rate where the env reports one, else the return."""
    return result.get("win_rate", result["episodic_return"])


def switch_due(switch_step: int | str, global_step: int, evals: Sequence[tuple[int, float]], budget: int) -> bool:
    """Whether phase 1 ends now: at a fixed `switch_step`, or for "auto" when `AUTO_SWITCH` fires
    on the phase-1 evals `(step, metric)` so far."""
    if switch_step == "auto":
        return AUTO_SWITCH.fires([s for s, _ in evals], [v for _, v in evals], budget)
    return global_step >= switch_step
