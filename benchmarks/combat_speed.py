"""Env steps per second of the combat env, one env on one core, random legal actions.

    python benchmarks/combat_speed.py [--steps 20000] [--repeats 3] [--maps 3m 3s5z ...]

Times what the env does per agent step through the PettingZoo API (`step` with observations,
masks, rewards and infos for all agents, plus `state()`), not the random policy or `reset`.
Each map runs `--repeats` times and the best rate is kept (as `timeit` does: other processes
only ever slow a run down). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from envs.combat import MAPS, combat_env


def steps_per_second(map_name: str, n_steps: int, seed: int = 0) -> tuple[float, float]:
    """(env steps/s, mean episode length) over n_steps agent steps of random legal play."""
    env = combat_env(map_name)
    rng = np.random.default_rng(seed)
    obs, infos = env.reset(seed=seed)
    env_time, episodes = 0.0, 0
    for _ in range(n_steps):
        # Sample a legal action per live agent outside the timed region.
        actions = {}
        for agent in env.agents:
            legal = np.flatnonzero(infos[agent]["action_mask"])
            actions[agent] = legal[rng.integers(len(legal))]
        start = time.perf_counter()
        obs, rewards, terminations, truncations, infos = env.step(actions)
        env.state()
        env_time += time.perf_counter() - start
        if not env.agents:
            episodes += 1
            obs, infos = env.reset()
    return n_steps / env_time, n_steps / max(episodes, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20_000, help="agent steps per map")
    parser.add_argument("--repeats", type=int, default=3, help="runs per map; the fastest is reported")
    parser.add_argument("--maps", nargs="+", default=list(MAPS), help="map names")
    args = parser.parse_args()
    steps_per_second(args.maps[0], 200)  # compile / load the numba kernels before timing
    print("| map | agents | enemies | env steps/s | mean episode length |")
    print("|---|---|---|---|---|")
    for name in args.maps:
        runs = [steps_per_second(name, args.steps, seed) for seed in range(args.repeats)]
        sps, length = max(runs)
        env = combat_env(name)
        print(f"| {name} | {env.n_allies} | {env.n_enemies} | {sps:,.0f} | {length:.0f} |")


if __name__ == "__main__":
    main()
