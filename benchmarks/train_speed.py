"""Training speed and size of each method, measured side by side in one run.

    python benchmarks/train_speed.py                      # about 12 minutes on 2 cores
    python benchmarks/train_speed.py --against none       # the four tables below only, about 3 minutes
    python benchmarks/train_speed.py --quick              # a smoke run

Prints the hardware, then the throughput goals of issue 36, measured side by side against the git
revision `--against` (default: 674cb77, main before that work began) checked out as a worktree:
each round runs every case once in each tree, alternating which goes first, so both see the same
load; a cell is the median over rounds of the median `charts/SPS` of a run's iterations (the first
left out). MaMuJoCo's raw single-agent env (random actions, benchmarks/env_speed.py) is timed in
the same round. The goals: at the paper's rollout shape, training SPS >= 0.5x the raw env on
walker3x2 and >= 0.35x on halfcheetah2x3, and >= 3x the old revision on 3m and MMM2; at the
defaults >= 1.5x the old revision on walker3x2, halfcheetah2x3 and 3m; phase 2 (PS+LoRA) no
slower per step than phase 1 by more than 1.15x. Then four tables:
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
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from _scripts import load_script  # noqa: E402

import envs  # noqa: E402
from sb3_lorasa.analysis import actor_sizes  # noqa: E402
from sb3_lorasa.lora import add_lora, merge_lora  # noqa: E402
from sb3_lorasa.networks import RecurrentActor  # noqa: E402
from sb3_lorasa.provenance import cpu_model  # noqa: E402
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
    """CPU model and torch's vector instruction set, core count and torch threads (the tables use one thread)."""
    return (f"{cpu_model()} ({torch.backends.cpu.get_cpu_capability()}), {os.cpu_count()} cores, "
            f"torch {torch.__version__}, {torch.get_num_threads()} torch thread(s)")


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


# ---- Throughput goals against another revision (issue 36) ------------------------------------------
ISSUE_36_BASE = "674cb77"  # main before the throughput work began
PAPER_SHAPE = {  # the paper's rollout shape: 16 x 250 on MaMuJoCo, 10 x 320 on combat maps, 1 minibatch, 5 epochs
    True: ["--num-envs", "16", "--num-steps", "250", "--num-minibatches", "1", "--update-epochs", "5"],
    False: ["--num-envs", "10", "--num-steps", "320", "--num-minibatches", "1", "--update-epochs", "5"],
}
# (case, env, goal kind, goal): "raw" is training SPS / raw env steps/s, "old" this tree's SPS / the old one's
GOALS = [
    ("paper shape", "walker3x2", "raw", 0.5),
    ("paper shape", "halfcheetah2x3", "raw", 0.35),
    ("paper shape", "3m", "old", 3.0),
    ("paper shape", "MMM2", "old", 3.0),
    ("defaults", "walker3x2", "old", 1.5),
    ("defaults", "halfcheetah2x3", "old", 1.5),
    ("defaults", "3m", "old", 1.5),
]


def tree_run(tree: Path, env: str, flags: list[str], iterations: int, runs_dir: Path, name: str) -> list[dict]:
    """`iterations` iterations of MAPPO in a checkout `tree` (its own code, in a subprocess); the CSV rows."""
    mamujoco = envs.is_mamujoco(env)
    shape = flags if "--num-envs" in flags else ["--num-envs", "8", "--num-steps", "250" if mamujoco else "100"]
    steps = int(shape[shape.index("--num-envs") + 1]) * int(shape[shape.index("--num-steps") + 1]) * iterations
    cmd = [sys.executable, str(tree / "algos" / "mappo_lora.py"), "--env", env, "--total-timesteps", str(steps),
           "--eval-interval", "0", "--eval-episodes", "1", "--save-interval", str(10**9), "--no-progress-bar",
           "--runs-dir", str(runs_dir), "--run-name", name, *flags]
    result = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(tree)})
    if result.returncode != 0:
        sys.exit(f"error: {' '.join(cmd)} failed in {tree}:\n{result.stderr[-2000:]}")
    with open(runs_dir / name / "progress.csv") as f:
        return list(csv.DictReader(f))


def raw_env_sps(env: str, seconds: float = 2.0) -> float:
    """Steps/s of the raw single-agent MuJoCo env under `env` (random actions), over about `seconds`."""
    from env_speed import runners  # benchmarks/env_speed.py

    raw = runners(env, 1)["raw"]
    rates, start = [], time.perf_counter()
    while time.perf_counter() - start < seconds:
        rates.append(raw.steps_per_s(500))
    return statistics.median(rates)


def goals_table(against: str, rounds: int, iterations: int) -> None:
    """Print the goals of issue 36, measured against revision `against` in the same rounds."""
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "old"
        added = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old), against],
                               capture_output=True, text=True)
        if added.returncode != 0:
            sys.exit(f"error: cannot check out revision {against!r}: {added.stderr.strip()}")
        revision = subprocess.run(["git", "-C", str(old), "log", "-1", "--format=%h of %cs"], capture_output=True,
                                  text=True).stdout.strip()[:90]
        sps = {(case, env, tree): [] for case, env, _, _ in GOALS for tree in ("this", "old")}
        raw, phases = {}, {"walker3x2": [], "3m": []}
        try:
            for r in range(rounds):
                for case, env, _, _ in GOALS:
                    flags = PAPER_SHAPE[envs.is_mamujoco(env)] if case == "paper shape" else []
                    trees = [("this", ROOT), ("old", old)]
                    for label, tree in trees if r % 2 == 0 else trees[::-1]:
                        name = f"{env}-{case[0]}-{label}-{r}"
                        rows = tree_run(tree, env, flags, iterations, Path(tmp) / "runs", name)
                        sps[(case, env, label)].append(statistics.median(column(rows, "charts/SPS")))
                    if case == "paper shape" and envs.is_mamujoco(env):
                        raw.setdefault(env, []).append(raw_env_sps(env))
                for env in phases:  # phase 2 against phase 1 in one run of this tree, switched halfway
                    half = iterations * (2000 if envs.is_mamujoco(env) else 800)  # default rollouts: 8 x 250, 8 x 100
                    rows = tree_run(ROOT, env, ["--rank", "8", "--switch-step", str(half)], 2 * iterations,
                                    Path(tmp) / "runs", f"{env}-phases-{r}")
                    phase_sps = [statistics.median(column(rows, "charts/SPS", phase)) for phase in (1, 2)]
                    phases[env].append(phase_sps[0] / phase_sps[1])
                print(f"round {r + 1} of {rounds} done", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], capture_output=True)

    print(f"\n## 0. Throughput goals (issue 36), against {revision}\n")
    print(f"MAPPO PS, {iterations} iterations per run, median of {rounds} rounds; paper shape: MaMuJoCo 16 x 250, "
          "combat 10 x 320, 1 minibatch, 5 epochs; defaults: 8 x 250 (4 minibatches) / 8 x 100 (1 minibatch).\n")
    print("| case | env | SPS, this checkout | SPS, old revision | this / old | raw env steps/s | this / raw | goal "
          "| met |")
    print("|---|---|---:|---:|---:|---:|---:|---|---|")
    for case, env, kind, goal in GOALS:
        this, then = (statistics.median(sps[(case, env, t)]) for t in ("this", "old"))
        pairs = zip(sps[(case, env, "this")], sps[(case, env, "old")], strict=True)
        ratio_old = statistics.median(a / b for a, b in pairs)
        raw_sps = statistics.median(raw[env]) if case == "paper shape" and env in raw else None
        ratio_raw = this / raw_sps if raw_sps else None
        value = ratio_raw if kind == "raw" else ratio_old
        raw_cells = f"{raw_sps:,.0f} | {ratio_raw:.2f}x" if raw_sps else "- | -"
        print(f"| {case} | {env} | {this:,.0f} | {then:,.0f} | {ratio_old:.2f}x | {raw_cells} | "
              f">= {goal}x {'raw' if kind == 'raw' else 'old'} | {'yes' if value >= goal else 'no'} |")
    for env, ratios in phases.items():
        ratio = statistics.median(ratios)
        print(f"| defaults, phase 1 / phase 2 per step | {env} | - | - | - | - | - | {ratio:.2f}x <= 1.15x | "
              f"{'yes' if ratio <= 1.15 else 'no'} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["3m", "2s3z", "halfcheetah2x3"])
    parser.add_argument("--steps", type=int, default=16_000, help="env steps per training run")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--against", default=ISSUE_36_BASE,
                        help="git revision for the goals table (0.), or 'none' to skip it")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the goals table")
    opts = parser.parse_args()
    steps = 3_200 if opts.quick else opts.steps
    torch.set_num_threads(1)
    print(f"Hardware: {hardware()}")
    if opts.against != "none":
        goals_table(opts.against, 1 if opts.quick else opts.rounds, 2 if opts.quick else 4)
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
