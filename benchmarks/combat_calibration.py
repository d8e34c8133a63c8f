"""How hard each combat map is: win rates of scripted teams against the built-in enemy, next to SMAC's.

    python benchmarks/combat_calibration.py [--episodes 200] [--maps 3m 2s3z ...]

Plays `--episodes` episodes per map and team (env seeds 0, 1, ...) with three teams: uniformly
random legal actions, SMAC's scripted team (`envs.combat.heuristic_policy`, SMAC's `heuristic_ai`)
and a team that focuses its fire (`envs.combat.focus_fire_policy`). Prints a markdown table, one
row per map: each win rate with its 95% Wilson score interval, and the SMAC paper's figure for
its heuristic team where the paper has one (recalled to about +-10 points, see docs/envs/combat.md).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

import numpy as np

from envs.combat import MAPS, CombatEnv, combat_env, focus_fire_policy, heuristic_policy, random_policy

# SMAC paper (Samvelyan et al. 2019), win rates of its heuristic team against the built-in AI.
SMAC_HEURISTIC = {"2s3z": 0.90, "3s5z": 0.42, "1c3s5z": 0.81, "MMM2": 0.0, "3s5z_vs_3s6z": 0.0}
Z95 = 1.959964


def wilson_interval(wins: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion wins / n."""
    p = wins / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(centre - half, 0.0), min(centre + half, 1.0)


def wins(env: CombatEnv, policy: Callable[[dict, dict], dict], episodes: int) -> int:
    """Episodes won out of `episodes`, env seeds 0 .. episodes - 1."""
    won = 0
    for seed in range(episodes):
        obs, infos = env.reset(seed=seed)
        while env.agents:
            obs, _, _, _, infos = env.step(policy(obs, infos))
        won += bool(next(iter(infos.values()))["battle_won"])
    return won


def cell(won: int, n: int) -> str:
    low, high = wilson_interval(won, n)
    return f"{won / n:.0%} [{low:.0%}, {high:.0%}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200, help="episodes per map and team")
    parser.add_argument("--maps", nargs="+", default=list(MAPS), choices=list(MAPS), help="map names")
    args = parser.parse_args()
    n = args.episodes
    print(f"Win rate [95% Wilson interval], {n} episodes per cell (env seeds 0-{n - 1}).")
    print()
    print("| map | random legal actions | SMAC heuristic team | focus-fire team | SMAC paper, heuristic |")
    print("|---|---|---|---|---|")
    for name in args.maps:
        env = combat_env(name)
        teams = [random_policy(np.random.default_rng(0)), heuristic_policy(env), focus_fire_policy(env)]
        cells = [cell(wins(env, team, n), n) for team in teams]
        paper = f"{SMAC_HEURISTIC[name]:.0%}" if name in SMAC_HEURISTIC else "-"
        print(f"| {name} | {' | '.join(cells)} | {paper} |", flush=True)


if __name__ == "__main__":
    main()
