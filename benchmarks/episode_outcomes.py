"""Greedy episodes of trained runs: each episode's return, length and outcome, and their means.

    python benchmarks/episode_outcomes.py runs/reproduce/paper/MMM2__mappo__ps__2__12000k --episodes 8

On the combat maps the shaped reward and the win rate can disagree: SMAC's reward is the absolute
value of each step's change in the enemies' hp and shields (plus kills), so an enemy medivac's
healing pays as damage does. A policy that keeps a battle going to the time limit while the enemy
heals can collect more than the 20 a clean win pays. This script shows which a policy does.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from sb3_lorasa.policy import load_policy


def episodes(run: Path, n: int) -> list[tuple[float, int, bool | None]]:
    """(return, length, won) of `n` greedy episodes, seeds 0..n-1 (won: None off the combat maps)."""
    policy = load_policy(run)
    env = policy.make_env()
    outcomes = []
    for seed in range(n):
        obs, _ = env.reset(seed=seed)
        state, start, done = None, True, False
        while not done:
            actions, state = policy.predict(obs, state, episode_start=start)
            obs, _, terminated, truncated, info = env.step(actions)
            start, done = False, terminated or truncated
        outcomes.append((info["episode"]["r"], info["episode"]["l"], info.get("battle_won")))
    return outcomes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run folders or checkpoint folders")
    parser.add_argument("--episodes", type=int, default=8)
    opts = parser.parse_args()
    print("| run | episodes: return / length / won | mean return | mean length | won |")
    print("|---|---|---:|---:|---:|")
    for run in opts.runs:
        rows = episodes(run, opts.episodes)
        each = ", ".join(f"{r:.1f} / {length} / {'yes' if won else 'no'}" for r, length, won in rows)
        wins = [won for _, _, won in rows if won is not None]
        print(f"| {run.name} | {each} | {statistics.mean(r for r, _, _ in rows):.1f} | "
              f"{statistics.mean(length for _, length, _ in rows):.0f} | "
              f"{f'{sum(wins)} of {len(wins)}' if wins else '-'} |", flush=True)


if __name__ == "__main__":
    main()
