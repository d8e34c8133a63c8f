"""Steps/s of each MaMuJoCo scenario: raw single-agent env vs gymnasium-robotics vs ours, in one run.

    python benchmarks/env_speed.py [--chunk 200] [--rounds 30] [--num-envs 16] [--scenarios walker3x2 ...]

Every env steps the same pre-drawn random actions (drawing them is not timed) from the same seed,
so all follow the same trajectory; episode resets are timed. The envs take turns, `--chunk` steps
each, for `--rounds` rounds; a table cell is the median over rounds of steps/s, and a ratio is the
median over rounds of (env steps/s / raw steps/s in the same round). Turns of a few milliseconds
let load from other processes hit all envs alike, which makes the ratios stable on a shared machine.
Then ours wrapped in `ArrayEnv` (the arrays the training scripts step), for scale, with and without
its checks of the env's outputs; the last column is the speed with checks over the speed without.

The second table takes the same turns with the two vec envs training can step, `--num-envs` envs
each, made as the scripts make them (`make_vec_env`, env i seeded i, so both follow the same
trajectories): SB3's DummyVecEnv of `ArrayEnv`s (`--vec-env dummy`) and `VecMaMuJoCoEnv`
(`--vec-env numpy`, the default); their steps/s count env steps (num-envs per vector step).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from gymnasium_robotics.envs.multiagent_mujoco.mujoco_multi import MultiAgentMujocoEnv

from envs import ArrayEnv
from envs.mamujoco import mamujoco_env, parse_name, walker3x2_factorization
from sb3_lorasa.vec_envs import make_vec_env

SCENARIOS = ("halfcheetah2x3", "walker3x2", "ant4x2", "humanoid9|8")
N_POOL = 1000  # pre-drawn actions, cycled


class Runner:
    """Steps one env (or vec env) through the action pool, resetting (timed) at episode ends."""

    def __init__(self, step: Callable[[int], bool], reset: Callable[[], None], env_steps_per_step: int = 1):
        self.step, self.reset, self.t = step, reset, 0
        self.env_steps_per_step = env_steps_per_step
        reset()

    def steps_per_s(self, n_steps: int) -> float:
        """Env steps per second over about `n_steps` env steps."""
        step, t0 = self.step, self.t
        calls = max(n_steps // self.env_steps_per_step, 1)
        start = time.perf_counter()
        for t in range(t0, t0 + calls):
            if step(t % N_POOL):
                self.reset()
        self.t = t0 + calls
        return calls * self.env_steps_per_step / (time.perf_counter() - start)


def runners(name: str, num_envs: int) -> dict[str, Runner]:
    scenario, conf = parse_name(name)
    factorization = walker3x2_factorization() if name == "walker3x2" else None
    gr = MultiAgentMujocoEnv(scenario, conf, agent_factorization=factorization)
    raw = gr.single_agent_env.unwrapped
    ours = mamujoco_env(name)
    array_env = ArrayEnv(mamujoco_env(name))
    unchecked_env = ArrayEnv(mamujoco_env(name), check_outputs=False)
    rng = np.random.default_rng(0)
    global_actions = rng.uniform(-1, 1, (N_POOL, raw.action_space.shape[0])).astype(np.float32)
    dict_actions = [gr.map_global_action_to_local_actions(a) for a in global_actions]
    array_actions = np.zeros((N_POOL, array_env.n_agents, array_env.act_dim), dtype=np.float32)
    for t, actions in enumerate(dict_actions):
        for i, agent in enumerate(array_env.agents):
            array_actions[t, i, : len(actions[agent])] = actions[agent]
    raw_steps = [0]

    def raw_step(t: int) -> bool:  # the unwrapped env has no time limit: cut at 1000 like TimeLimit
        _, _, terminated, _, _ = raw.step(global_actions[t])
        raw_steps[0] += 1
        return terminated or raw_steps[0] >= 1000

    def raw_reset() -> None:
        raw.reset(seed=0)
        raw_steps[0] = 0

    def pz_step(env) -> Callable[[int], bool]:
        def step(t: int) -> bool:
            env.step(dict_actions[t])
            return not env.agents

        return step

    def array_step(env: ArrayEnv) -> Callable[[int], bool]:
        def step(t: int) -> bool:
            _, _, terminated, truncated, _ = env.step(array_actions[t])
            return terminated or truncated

        return step

    def vec_step(venv) -> Callable[[int], bool]:
        # env i steps the pool from offset i * (N_POOL // num_envs); the vec env resets envs itself
        offsets = np.arange(num_envs) * (N_POOL // num_envs)
        vec_actions = array_actions[(np.arange(N_POOL)[:, None] + offsets) % N_POOL]

        def step(t: int) -> bool:
            venv.step(vec_actions[t])
            return False

        return step

    dummy, vec = (make_vec_env(name, num_envs, 0, kind) for kind in ("dummy", "numpy"))
    return {
        "raw": Runner(raw_step, raw_reset),
        "gr": Runner(pz_step(gr), lambda: gr.reset(seed=0)),
        "ours": Runner(pz_step(ours), lambda: ours.reset(seed=0)),
        "array": Runner(array_step(array_env), lambda: array_env.reset(seed=0)),
        "unchecked": Runner(array_step(unchecked_env), lambda: unchecked_env.reset(seed=0)),
        "dummy": Runner(vec_step(dummy), dummy.reset, num_envs),
        "vec": Runner(vec_step(vec), vec.reset, num_envs),
    }


def bench(name: str, chunk: int, rounds: int, num_envs: int) -> tuple[dict[str, float], dict[str, float]]:
    """(median steps/s, median per-round ratio to raw) per env kind."""
    envs = runners(name, num_envs)
    sps = {key: [] for key in envs}
    for _ in range(rounds):
        for key, runner in envs.items():
            sps[key].append(runner.steps_per_s(chunk))
    raw = np.array(sps["raw"])
    medians = {k: float(np.median(v)) for k, v in sps.items()}
    ratios = {k: float(np.median(np.array(v) / raw)) for k, v in sps.items()}
    ratios["checks"] = float(np.median(np.array(sps["array"]) / np.array(sps["unchecked"])))
    ratios["vec/dummy"] = float(np.median(np.array(sps["vec"]) / np.array(sps["dummy"])))
    return medians, ratios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chunk", type=int, default=200, help="steps per turn")
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--num-envs", type=int, default=16, help="envs per vec env (second table)")
    parser.add_argument("--scenarios", nargs="*", default=list(SCENARIOS))
    args = parser.parse_args()
    print("| scenario | raw env steps/s | gymnasium-robotics (x raw) | ours (x raw) | ours in ArrayEnv (x raw) | "
          "ArrayEnv, output checks off (x raw) | checks on / off |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    vec_rows = []
    for name in args.scenarios:
        sps, ratio = bench(name, args.chunk, args.rounds, args.num_envs)
        cells = [f"{sps[k]:,.0f} ({ratio[k]:.2f}x)" for k in ("gr", "ours", "array", "unchecked")]
        print(f"| {name} | {sps['raw']:,.0f} | " + " | ".join(cells) + f" | {ratio['checks']:.3f}x |", flush=True)
        cells = [f"{sps[k]:,.0f} ({ratio[k]:.2f}x)" for k in ("dummy", "vec")]
        vec_rows.append(f"| {name} | {sps['raw']:,.0f} | " + " | ".join(cells) + f" | {ratio['vec/dummy']:.2f}x |")
    E = args.num_envs
    print(f"\n| scenario | raw env steps/s | DummyVecEnv of {E} ArrayEnvs (x raw) | VecMaMuJoCoEnv, {E} envs (x raw) | "
          "VecMaMuJoCoEnv / DummyVecEnv |")
    print("|---|---:|---:|---:|---:|")
    print("\n".join(vec_rows))


if __name__ == "__main__":
    main()
