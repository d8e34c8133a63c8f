"""The `--switch-step auto` rule (sb3_lorasa/switch.py) on synthetic eval curves."""

import numpy as np
import pytest

from sb3_lorasa.switch import AUTO_SWITCH, AutoSwitch, switch_due, switch_metric

BUDGET = 1_000_000
STEPS = np.arange(1, 21) * BUDGET / 20  # an eval every 5% of the budget


def logistic(center: float, scale: float) -> np.ndarray:
    return 1 / (1 + np.exp(-(STEPS - center * BUDGET) / (scale * BUDGET)))


def test_a_learning_curve_switches_past_its_steep_part_before_its_plateau():
    curve = 100 + 900 * logistic(0.35, 0.1)  # steepest at 35% of the budget, flat from about 80%
    step = AUTO_SWITCH.first_switch(list(STEPS), list(curve), BUDGET)
    level = (curve[list(STEPS).index(step)] - 100) / 900
    assert 0.35 * BUDGET < step < 0.7 * BUDGET
    assert 0.75 < level < 0.97  # competent, not yet on the plateau


def test_a_saturating_curve_switches_earlier_than_a_late_one():
    early = AUTO_SWITCH.first_switch(list(STEPS), list(1 - np.exp(-STEPS / (0.15 * BUDGET))), BUDGET)
    late = AUTO_SWITCH.first_switch(list(STEPS), list(logistic(0.45, 0.08)), BUDGET)
    assert 0.1 * BUDGET <= early < late


def test_no_learning_or_no_slowing_falls_back_to_the_latest_switch():
    for curve in (np.zeros(20), STEPS / BUDGET):  # flat at zero; still rising steadily
        assert AUTO_SWITCH.first_switch(list(STEPS), list(curve), BUDGET) == 0.7 * BUDGET


def test_never_before_the_earliest_switch():
    quick = np.minimum(STEPS / (0.05 * BUDGET), 1.0)  # learned in the first eval interval
    assert AUTO_SWITCH.first_switch(list(STEPS), list(quick), BUDGET) >= 0.1 * BUDGET


def test_a_dip_is_not_competent():
    curve = 1 - np.exp(-STEPS / (0.1 * BUDGET))
    rule = AutoSwitch(min_fraction=0.0)
    step = rule.first_switch(list(STEPS), list(curve), BUDGET)
    k = list(STEPS).index(step)
    dipped = curve.copy()
    dipped[k - 2 : k + 1] = 0.2  # the evals that made it fire collapse
    assert not rule.fires(list(STEPS[: k + 1]), list(dipped[: k + 1]), BUDGET)


@pytest.mark.parametrize("seed", range(5))
def test_noisy_curves_switch_inside_the_allowed_range(seed):
    noise = np.random.default_rng(seed).normal(0, 100, STEPS.size)
    step = AUTO_SWITCH.first_switch(list(STEPS), list(1000 * logistic(0.35, 0.1) + noise), BUDGET)
    assert 0.1 * BUDGET <= step <= 0.7 * BUDGET


def test_online_decisions_equal_the_offline_first_switch():
    curve = 1000 * logistic(0.3, 0.1) + np.random.default_rng(7).normal(0, 50, STEPS.size)
    evals = []
    for step, value in zip(STEPS, curve, strict=True):
        evals.append((step, value))
        if switch_due("auto", step, evals, BUDGET):
            break
    assert evals[-1][0] == AUTO_SWITCH.first_switch(list(STEPS), list(curve), BUDGET)


def test_fixed_switch_steps_and_the_watched_metric():
    assert switch_due(3000, 3200, [], 10_000) and not switch_due(3000, 2400, [], 10_000)
    assert not switch_due("auto", 0, [], 10_000)
    assert switch_metric({"episodic_return": 5.0, "win_rate": 0.25}) == 0.25
    assert switch_metric({"episodic_return": 5.0}) == 5.0


def test_script_switches_on_auto_and_a_resume_keeps_the_evals(tmp_path):
    """3m learns nothing in 1600 steps, so auto falls back to the first eval at >= 70% of the run's
    --total-timesteps (1200). A run stopped at 400 and resumed to 1600 carries its phase-1 evals in
    the checkpoint: it ends with the same eval history and the same switch step."""
    from dataclasses import replace

    from _scripts import load_script, quick_args, read_csv

    from sb3_lorasa.checkpoints import load_checkpoint
    from sb3_lorasa.errors import ConfigError

    mappo = load_script("mappo_lora")
    common = dict(rank=4, switch_step="auto", eval_interval=200)
    straight = mappo.main(quick_args(mappo, tmp_path, "3m", "straight", total_timesteps=1600, **common))
    first = mappo.main(quick_args(mappo, tmp_path, "3m", "halves", total_timesteps=400, **common))
    assert [step for step, _ in load_checkpoint(first)[0]["evals"]] == [200, 400]
    resumed = mappo.main(replace(quick_args(mappo, tmp_path, "3m", "x", total_timesteps=1600), resume=str(first)))
    evals = load_checkpoint(straight)[0]["evals"]
    assert [step for step, _ in evals] == [200, 400, 600, 800, 1000, 1200]  # phase 1 only
    assert load_checkpoint(resumed)[0]["evals"] == evals

    def switched_at(rows: list[dict]) -> int:
        return min(int(r["time/total_timesteps"]) for r in rows if r["phase"] == "2") - 200  # first phase-2 row

    assert switched_at(read_csv(straight)) == switched_at(read_csv(resumed, "progress_resumed_at_400.csv")) == 1200
    with pytest.raises(ConfigError, match="needs --eval-interval"):
        mappo.main(quick_args(mappo, tmp_path, "3m", "bad", rank=4, switch_step="auto", eval_interval=0))
