"""Env steps per second of the combat env, one env on one core, random legal actions.

    python benchmarks/combat_speed.py [--steps 20000] [--repeats 3] [--maps 3m 3s5z ...]
                                      [--array-maps 3m 3s5z] [--chunk 200] [--rounds 30]
                                      [--vec-maps 3m 3s5z] [--vec-envs 64] [--vec-chunk 20]

Times what the env does per agent step through the PettingZoo API (`step` with observations,
masks, rewards and infos for all agents, plus `state()`), not the random policy or `reset`.
Each map runs `--repeats` times and the best rate is kept (as `timeit` does: other processes
only ever slow a run down). Prints a markdown table.

A second table compares the raw env with the same env in `ArrayEnv` (the arrays the training
scripts step) on `--array-maps`: both play the same random legal actions from the same seed, so
follow the same trajectory, and take turns of `--chunk` steps for `--rounds` rounds; a cell is the
median over rounds, the ratio the median of per-round ratios (stable on a shared machine, as in
benchmarks/env_speed.py). Here episode resets are timed too.

A third table compares the two vec envs the training scripts can step on `--vec-maps`, with
`--vec-envs` copies on one core: SB3's `DummyVecEnv` of `ArrayEnv`s (`--vec-env dummy`) and the
vectorised `VecCombatEnv` (`--vec-env numba`, the default for combat maps). Both get the same
seeds and the same random legal actions, so they follow the same trajectories (checked), and take
turns of `--vec-chunk` vector steps for `--rounds` rounds, auto-resets included. A cell counts env
steps (vector steps x envs) per second.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv

from envs import ArrayEnv
from envs.combat import MAPS, combat_env
from envs.vec_combat import VecCombatEnv

N_POOL = 4096  # pre-drawn uniform numbers that pick the random legal actions, cycled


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


class _Turns:
    """Steps one env (raw or in ArrayEnv) on through its trajectory, `n` steps per call."""

    def __init__(self, map_name: str, array: bool):
        combat = combat_env(map_name)
        self.env = ArrayEnv(combat) if array else combat
        self.array, self.t = array, 0
        self.index = {agent: i for i, agent in enumerate(combat.possible_agents)}
        self.picks = np.random.default_rng(0).random((N_POOL, len(self.index)))
        self._reset()

    def _reset(self) -> None:
        if self.array:
            self.masks = self.env.reset(seed=0)[0]["action_mask"]
        else:
            _, infos = self.env.reset(seed=0)
            self.masks = {agent: info["action_mask"] for agent, info in infos.items()}

    def steps_per_s(self, n: int) -> float:
        env, elapsed = self.env, 0.0
        for _ in range(n):
            picks = self.picks[self.t % N_POOL]
            self.t += 1
            if self.array:  # the same choice per agent as below, from the same mask
                pairs = zip(self.masks, picks, strict=True)
                action = np.array([np.flatnonzero(m)[int(p * np.count_nonzero(m))] for m, p in pairs])
                start = time.perf_counter()
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
                if done:
                    obs, _ = env.reset(seed=0)
                elapsed += time.perf_counter() - start
                self.masks = obs["action_mask"]
            else:
                actions = {}
                for agent in env.agents:
                    legal = np.flatnonzero(self.masks[agent])
                    actions[agent] = int(legal[int(picks[self.index[agent]] * len(legal))])
                start = time.perf_counter()
                _, _, _, _, infos = env.step(actions)
                env.state()
                if not env.agents:
                    _, infos = env.reset(seed=0)
                elapsed += time.perf_counter() - start
                self.masks = {agent: info["action_mask"] for agent, info in infos.items()}
        return n / elapsed


def raw_vs_array(map_name: str, chunk: int, rounds: int) -> tuple[float, float, float]:
    """(raw steps/s, ArrayEnv steps/s, median per-round ratio), interleaved turns."""
    raw, array = _Turns(map_name, array=False), _Turns(map_name, array=True)
    rates = np.array([(raw.steps_per_s(chunk), array.steps_per_s(chunk)) for _ in range(rounds)])
    return float(np.median(rates[:, 0])), float(np.median(rates[:, 1])), float(np.median(rates[:, 1] / rates[:, 0]))


class _VecTurns:
    """Steps one vec env (DummyVecEnv of ArrayEnvs, or VecCombatEnv) on, `n` vector steps per call."""

    def __init__(self, map_name: str, n_envs: int, vectorised: bool):
        if vectorised:
            self.env = VecCombatEnv(combat_env(map_name), n_envs)
        else:
            self.env = DummyVecEnv([lambda: ArrayEnv(combat_env(map_name)) for _ in range(n_envs)])
        self.env.seed(0)
        self.obs = self.env.reset()
        self.rng = np.random.default_rng(0)
        self.trace: list[np.ndarray] = []  # the obs of each turn's last step, to check both agree

    def steps_per_s(self, n: int) -> float:
        elapsed = 0.0
        for _ in range(n):
            masks = self.obs["action_mask"]  # a uniform legal action per agent (not timed)
            actions = np.argmax(np.where(masks > 0, self.rng.random(masks.shape), -1.0), axis=-1)
            start = time.perf_counter()
            self.obs, _, _, _ = self.env.step(actions)
            elapsed += time.perf_counter() - start
        self.trace.append(self.obs["obs"])
        return n * self.env.num_envs / elapsed


def dummy_vs_vectorised(map_name: str, n_envs: int, chunk: int, rounds: int) -> tuple[float, float, float]:
    """(DummyVecEnv steps/s, VecCombatEnv steps/s, median per-round ratio), interleaved turns."""
    old, new = _VecTurns(map_name, n_envs, vectorised=False), _VecTurns(map_name, n_envs, vectorised=True)
    new.steps_per_s(1)  # compile / load the kernels
    old.steps_per_s(1)
    rates = np.array([(old.steps_per_s(chunk), new.steps_per_s(chunk)) for _ in range(rounds)])
    if not all(np.array_equal(a, b) for a, b in zip(old.trace, new.trace, strict=True)):
        raise RuntimeError(f"{map_name}: VecCombatEnv left the DummyVecEnv trajectory")
    return float(np.median(rates[:, 0])), float(np.median(rates[:, 1])), float(np.median(rates[:, 1] / rates[:, 0]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20_000, help="agent steps per map")
    parser.add_argument("--repeats", type=int, default=3, help="runs per map; the fastest is reported")
    parser.add_argument("--maps", nargs="+", default=list(MAPS), help="map names")
    parser.add_argument("--array-maps", nargs="*", default=["3m", "3s5z"], help="maps for raw vs ArrayEnv")
    parser.add_argument("--chunk", type=int, default=200, help="raw vs ArrayEnv: steps per turn")
    parser.add_argument("--rounds", type=int, default=30, help="raw vs ArrayEnv: turns per env")
    parser.add_argument("--vec-maps", nargs="*", default=["3m", "3s5z"], help="maps for DummyVecEnv vs VecCombatEnv")
    parser.add_argument("--vec-envs", type=int, default=64, help="DummyVecEnv vs VecCombatEnv: envs per vec env")
    parser.add_argument("--vec-chunk", type=int, default=20, help="DummyVecEnv vs VecCombatEnv: vector steps per turn")
    args = parser.parse_args()
    steps_per_second(args.maps[0], 200)  # compile / load the numba kernels before timing
    print("| map | agents | enemies | env steps/s | mean episode length |")
    print("|---|---|---|---|---|")
    for name in args.maps:
        runs = [steps_per_second(name, args.steps, seed) for seed in range(args.repeats)]
        sps, length = max(runs)
        env = combat_env(name)
        print(f"| {name} | {env.n_allies} | {env.n_enemies} | {sps:,.0f} | {length:.0f} |", flush=True)
    if args.array_maps:
        print()
        print("| map | raw env steps/s | in ArrayEnv steps/s (x raw) |")
        print("|---|---:|---:|")
        for name in args.array_maps:
            raw, array, ratio = raw_vs_array(name, args.chunk, args.rounds)
            print(f"| {name} | {raw:,.0f} | {array:,.0f} ({ratio:.2f}x) |", flush=True)
    if args.vec_maps:
        print()
        print(f"| map | {args.vec_envs} envs: DummyVecEnv + ArrayEnv steps/s | VecCombatEnv steps/s (x dummy) |")
        print("|---|---:|---:|")
        for name in args.vec_maps:
            old, new, ratio = dummy_vs_vectorised(name, args.vec_envs, args.vec_chunk, args.rounds)
            print(f"| {name} | {old:,.0f} | {new:,.0f} ({ratio:.2f}x) |", flush=True)


if __name__ == "__main__":
    main()
