"""Steps/s of each MaMuJoCo scenario: raw single-agent env vs gymnasium-robotics vs ours, in one run.

The last column is ours wrapped in `ArrayEnv` (the arrays the training scripts step), for scale.

    python benchmarks/env_speed.py [--steps 1000] [--repeats 10]

All three step the same pre-drawn random actions from the same seed (drawing them is not timed) and
reset on episode end (timed). They run in turns, `--repeats` short runs each, and the best run of
each is kept: on a shared machine, the best of many short runs is the least disturbed measurement.
Prints a markdown table.
"""

from __future__ import annotations

import argparse
import time
from typing import Callable

import numpy as np
from gymnasium_robotics.envs.multiagent_mujoco.mujoco_multi import MultiAgentMujocoEnv

from envs import ArrayEnv
from envs.mamujoco import mamujoco_env, parse_name, walker3x2_factorization

SCENARIOS = ("halfcheetah2x3", "walker3x2", "ant4x2", "humanoid9|8")


def _steps_per_s(step: Callable[[int], bool], reset: Callable[[], None], n_steps: int) -> float:
    """Time `n_steps` calls of `step(t)` (which returns True when the episode ended)."""
    reset()
    start = time.perf_counter()
    for t in range(n_steps):
        if step(t):
            reset()
    return n_steps / (time.perf_counter() - start)


def bench(name: str, n_steps: int, repeats: int) -> dict[str, float]:
    scenario, conf = parse_name(name)
    factorization = walker3x2_factorization() if name == "walker3x2" else None
    gr = MultiAgentMujocoEnv(scenario, conf, agent_factorization=factorization)
    ours = mamujoco_env(name)
    raw = gr.single_agent_env.unwrapped
    rng = np.random.default_rng(0)
    n_pool = 1000
    global_actions = rng.uniform(-1, 1, (n_pool, raw.action_space.shape[0])).astype(np.float32)
    dict_actions = [gr.map_global_action_to_local_actions(a) for a in global_actions]
    array_env = ArrayEnv(mamujoco_env(name))
    array_actions = np.zeros((n_pool, array_env.n_agents, array_env.act_dim), dtype=np.float32)
    for t, actions in enumerate(dict_actions):
        for i, agent in enumerate(array_env.agents):
            array_actions[t, i, : len(actions[agent])] = actions[agent]

    def raw_step(t: int) -> bool:
        _, _, terminated, _, _ = raw.step(global_actions[t % n_pool])
        return terminated or t % 1000 == 999  # raw has no time limit; cut episodes as TimeLimit would

    def pz_step(env) -> Callable[[int], bool]:
        def step(t: int) -> bool:
            env.step(dict_actions[t % n_pool])
            return not env.agents

        return step

    def array_step(t: int) -> bool:
        _, _, terminated, truncated, _ = array_env.step(array_actions[t % n_pool])
        return terminated or truncated

    runs = {
        "raw": (raw_step, lambda: raw.reset(seed=0)),
        "gr": (pz_step(gr), lambda: gr.reset(seed=0)),
        "ours": (pz_step(ours), lambda: ours.reset(seed=0)),
        "array": (array_step, lambda: array_env.reset(seed=0)),
    }
    best = dict.fromkeys(runs, 0.0)
    for _ in range(repeats):  # interleave so drifting machine load hits all three alike
        for key, (step, reset) in runs.items():
            best[key] = max(best[key], _steps_per_s(step, reset, n_steps))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--scenarios", nargs="*", default=list(SCENARIOS))
    args = parser.parse_args()
    print("| scenario | raw env steps/s | gymnasium-robotics (x raw) | ours (x raw) | ours in ArrayEnv (x raw) |")
    print("|---|---:|---:|---:|---:|")
    for name in args.scenarios:
        sps = bench(name, args.steps, args.repeats)
        cells = [f"{sps[k]:,.0f} ({sps[k] / sps['raw']:.2f}x)" for k in ("gr", "ours", "array")]
        print(f"| {name} | {sps['raw']:,.0f} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
