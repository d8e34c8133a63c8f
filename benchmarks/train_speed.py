"""Training speed and size of each method, measured side by side in one run.

    python benchmarks/train_speed.py              # about 3 minutes on 2 cores
    python benchmarks/train_speed.py --quick      # a smoke run

Prints the hardware, then four tables:
 1. training SPS of the MAPPO script vs the SPS of stepping the same vec envs with random actions
    (goal >= 0.6). The vec env is the one training uses (`--vec-env auto`): the numba-vectorised
    combat env for combat maps, SB3's DummyVecEnv of ArrayEnvs otherwise; the table names it;
 2. update time (`time/update_s`) of PS+LoRA (phase-2 iterations) and NPS relative to PS, and of
    A2PO relative to MAPPO, both with their defaults and both with 1 minibatch (goal PS+LoRA <= 1.2x,
    A2PO <= 1.5x);
 3. per-env-step actor inference: merged adapters vs PS (goal <= 1.1x);
 4. actor parameters (total / trainable) of each method, on the env and vs the number of agents
    (the paper's Figure 3 (1)).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _scripts import load_script  # noqa: E402

from sb3_lorasa.analysis import actor_sizes  # noqa: E402
from sb3_lorasa.lora import add_lora, merge_lora  # noqa: E402
from sb3_lorasa.networks import RecurrentActor  # noqa: E402
from sb3_lorasa.vec_envs import EnvSpec, make_array_env, make_vec_env  # noqa: E402

mappo = load_script("mappo_lora")


def run_script(module, env: str, steps: int, runs_dir: str, name: str, **flags) -> list[dict]:
    args = module.Args(
        env=env,
        total_timesteps=steps,
        eval_interval=0,
        eval_episodes=1,
        progress_bar=False,
        runs_dir=runs_dir,
        run_name=name,
        save_interval=10**9,
        **flags,
    )
    with contextlib.redirect_stdout(io.StringIO()):  # the script's per-iteration tables
        module.main(args)
    with open(Path(runs_dir) / name / "progress.csv") as f:
        return list(csv.DictReader(f))


def column(rows: list[dict], key: str, phase: int | None = None) -> list[float]:
    return [
        float(r[key])
        for r in rows[1:]  # the first iteration pays for warm-up
        if r.get(key) and (phase is None or int(float(r["phase"])) == phase)
    ]


def hardware() -> str:
    """CPU model, core count and torch threads (the tables use one thread)."""
    model = platform.processor() or "unknown CPU"
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    return f"{model}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} torch thread(s)"


def random_stepping_sps(env: str, num_envs: int, steps: int, seed: int = 0) -> tuple[float, str]:
    """SPS of the training vec env (`--vec-env auto`) with random actions, and its class name."""
    vec_env = make_vec_env(env, num_envs, seed)
    kind = type(vec_env).__name__
    spec = EnvSpec.of(make_array_env(env))
    obs = vec_env.reset()
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    for _ in range(steps // num_envs):
        if spec.discrete:  # a uniformly random legal action per agent
            scores = rng.random(obs["action_mask"].shape) * obs["action_mask"]
            actions = scores.argmax(-1)
        else:
            actions = rng.uniform(spec.action_low, spec.action_high, (num_envs, *spec.action_low.shape))
        obs, _, _, _ = vec_env.step(actions)
    vec_env.close()
    return steps / (time.perf_counter() - start), kind


def inference_ms(actor: RecurrentActor, num_envs: int, repeats: int) -> float:
    obs = torch.randn(1, num_envs, actor.n_agents, actor.fc1.in_features - actor.n_agents)
    hidden = actor.initial_state(num_envs)
    starts = torch.zeros(1, num_envs)
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(100):
                actor(obs, hidden, starts)
            times.append((time.perf_counter() - t0) * 10)  # ms per call
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["3m", "2s3z", "halfcheetah2x3"])
    parser.add_argument("--steps", type=int, default=16_000, help="env steps per training run")
    parser.add_argument("--quick", action="store_true")
    opts = parser.parse_args()
    steps = 3_200 if opts.quick else opts.steps
    torch.set_num_threads(1)
    a2po = None
    if (Path(mappo.__file__).parent / "a2po_lora.py").exists():
        a2po = load_script("a2po_lora")

    speed_rows, update_rows = [], []
    with tempfile.TemporaryDirectory() as runs_dir:
        for env in opts.envs:
            ps = run_script(mappo, env, steps, runs_dir, f"{env}-ps")
            lora = run_script(mappo, env, steps, runs_dir, f"{env}-lora", rank=8, switch_step=steps // 4)
            nps = run_script(mappo, env, steps, runs_dir, f"{env}-nps", sharing="nps")
            train_sps = statistics.median(column(ps, "charts/SPS"))
            random_sps, kind = random_stepping_sps(env, 8, steps)
            speed_rows.append((env, train_sps, random_sps, kind))
            ps_update = statistics.median(column(ps, "time/update_s"))
            row = [
                env,
                ps_update,
                statistics.median(column(lora, "time/update_s", phase=2)) / ps_update,
                statistics.median(column(nps, "time/update_s")) / ps_update,
            ]
            if a2po is not None:
                a2po_rows = run_script(a2po, env, steps, runs_dir, f"{env}-a2po")
                row.append(statistics.median(column(a2po_rows, "time/update_s")) / ps_update)
                one = run_script(mappo, env, steps, runs_dir, f"{env}-ps-mb1", num_minibatches=1)
                row.append(
                    statistics.median(column(a2po_rows, "time/update_s"))
                    / statistics.median(column(one, "time/update_s"))
                )
            update_rows.append(row)

    print(f"\nHardware: {hardware()}")
    print("\n## 1. Training SPS vs random-action stepping (MAPPO PS, 8 envs, one torch thread)\n")
    print("| env | training SPS | vec env | random-action SPS | ratio (goal >= 0.6) |\n|---|---:|---|---:|---:|")
    for env, train_sps, random_sps, kind in speed_rows:
        print(f"| {env} | {train_sps:,.0f} | {kind} | {random_sps:,.0f} | {train_sps / random_sps:.2f} |")

    print("\n## 2. Update time per iteration, relative to MAPPO PS\n")
    header = "| env | PS update (s) | PS+LoRA / PS (goal <= 1.2) | NPS / PS |"
    print(header + (" A2PO / MAPPO, defaults (goal <= 1.5) | A2PO / MAPPO, both 1 minibatch |" if a2po else ""))
    print("|---|---:|---:|---:|" + ("---:|---:|" if a2po else ""))
    for row in update_rows:
        print(f"| {row[0]} | {row[1]:.3f} | " + " | ".join(f"{x:.2f}x" for x in row[2:]) + " |")

    print("\n## 3. Actor inference per env step (8 envs, ms per call, no autograd), merged LoRA vs PS\n")
    print("| env | agents | PS | merged PS+LoRA | ratio (goal <= 1.1) |\n|---|---:|---:|---:|---:|")
    repeats = 5 if opts.quick else 15
    for env in opts.envs:
        spec = EnvSpec.of(make_array_env(env))
        torch.manual_seed(0)
        ps_actor = RecurrentActor(spec.obs_dim, spec.n_agents, spec.action_dim, spec.discrete)
        merged = merge_lora(add_lora(RecurrentActor(spec.obs_dim, spec.n_agents, spec.action_dim, spec.discrete), 8))
        pairs = [(inference_ms(ps_actor, 8, repeats), inference_ms(merged, 8, repeats)) for _ in range(3)]
        ps_ms, merged_ms = (statistics.median(p[i] for p in pairs) for i in (0, 1))
        ratio = statistics.median(m / p for p, m in pairs)
        print(f"| {env} | {spec.n_agents} | {ps_ms:.3f} | {merged_ms:.3f} | {ratio:.2f}x |")

    print("\n## 4. Actor parameters (total / trainable), rank 8, SePS with 2 clusters\n")
    methods = list(actor_sizes(EnvSpec.of(make_array_env("3m")), 8, [0, 0, 1]))
    print("| setting | " + " | ".join(methods) + " |\n|---|" + "---:|" * len(methods))
    for env in opts.envs:
        spec = EnvSpec.of(make_array_env(env))
        clusters = [0] * (spec.n_agents // 2) + [1] * (spec.n_agents - spec.n_agents // 2)
        sizes = actor_sizes(spec, 8, clusters)
        print(f"| {env} ({spec.n_agents} agents) | " + " | ".join(f"{t:,} / {tr:,}" for t, tr in sizes.values()) + " |")
    for n_agents in (2, 4, 8, 16, 32):
        spec = EnvSpec(n_agents, 64, 128, True, 16)  # a synthetic SMAC-sized agent
        sizes = actor_sizes(spec, 8, [i % 2 for i in range(n_agents)])
        print(
            f"| {n_agents} agents, obs 64, 16 actions | "
            + " | ".join(f"{t:,} / {tr:,}" for t, tr in sizes.values())
            + " |"
        )


if __name__ == "__main__":
    main()
