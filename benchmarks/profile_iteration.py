"""Where one training iteration spends its time, at the paper's rollout shape (issue: throughput).

    python benchmarks/profile_iteration.py                      # walker3x2, halfcheetah2x3, 3m, MMM2
    python benchmarks/profile_iteration.py --envs 3m --iterations 5 --flags="--rank 8 --switch-step 1"

Runs `algos/mappo_lora.py` in this process (one torch thread, no evals) for a few iterations of the
paper's shape: MaMuJoCo 16 envs x 250 steps, combat maps 10 x 320, 1 minibatch, 5 epochs. Timers
wrap the vec env's `step_wait` and the actor's and critic's `forward`, so the rollout splits into
the env, the actor, the critic and the rest of the loop (sampling, conversions, the buffer, GAE), and
the update into the networks' forward passes and the rest (losses, backward, Adam). The script's own
`time/rollout_s` and `time/update_s` are the totals; the first iteration (warm-up) is left out.

A second table sets the update against the machine: its multiply-adds (each layer's weight size per
agent-step, the critic's first layer once per state; the backward counted as twice the forward) per
second of `time/update_s`, next to the rate of one matmul of the update's own size on this core.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import shlex
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch
from stable_baselines3.common.logger import Logger

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _scripts import load_script  # noqa: E402

import envs  # noqa: E402
from sb3_lorasa.lora import agent_layers  # noqa: E402
from sb3_lorasa.networks import Critic, RecurrentActor, RecurrentCritic  # noqa: E402
from sb3_lorasa.presets import preset_cli  # noqa: E402
from sb3_lorasa.vec_envs import EnvSpec, make_array_env, make_vec_env  # noqa: E402

PAPER_SHAPE = {True: ["--num-envs", "16", "--num-steps", "250"], False: ["--num-envs", "10", "--num-steps", "320"]}


_timing = []  # the timed call running now: a call inside it (the recurrent critic's body) counts for it


@contextlib.contextmanager
def timed(owner: type, method: str, totals: dict, key) -> None:
    """Add the seconds of every outermost call of `owner.method` to `totals[key(grad enabled)]`."""
    original = getattr(owner, method)

    def wrapper(self, *args, **kwargs):
        if _timing:
            return original(self, *args, **kwargs)
        _timing.append(method)
        start = time.perf_counter()
        try:
            return original(self, *args, **kwargs)
        finally:
            totals[key(torch.is_grad_enabled())] += time.perf_counter() - start
            _timing.pop()

    setattr(owner, method, wrapper)
    try:
        yield
    finally:
        setattr(owner, method, original)


def profile(env: str, iterations: int, flags: list[str]) -> dict[str, float]:
    mappo = load_script("mappo_lora")
    shape = PAPER_SHAPE[envs.is_mamujoco(env)]
    steps = int(shape[1]) * int(shape[3]) * iterations
    argv = ["--env", env, "--total-timesteps", str(steps), "--num-minibatches", "1", "--update-epochs", "5",
            "--eval-interval", "0", "--eval-episodes", "1", "--save-interval", str(10**9), "--no-progress-bar",
            *shape, *flags]
    totals: dict[str, float] = defaultdict(float)
    with tempfile.TemporaryDirectory() as runs_dir:
        # as the script reads its flags: with --preset, every flag given wins over the preset's value
        args = preset_cli(mappo.Args, "mappo", mappo.DEFAULT_ENV, [*argv, "--runs-dir", runs_dir, "--run-name", "p"])
        vec_env = type(make_vec_env(env, 1, 0))  # the class training steps (--vec-env auto)
        marks = []  # the timers at each logger dump: the end of each iteration
        dump = Logger.dump

        def marked(self, *a, **k):
            marks.append(dict(totals))
            return dump(self, *a, **k)

        with contextlib.ExitStack() as stack:
            stack.enter_context(timed(vec_env, "step_wait", totals, lambda grad: "env"))
            stack.enter_context(timed(RecurrentActor, "forward", totals, lambda g: "actor_fwd" if g else "actor"))
            for critic in (Critic, RecurrentCritic):
                stack.enter_context(timed(critic, "forward", totals, lambda g: "critic_fwd" if g else "critic"))
            stack.enter_context(contextlib.redirect_stdout(io.StringIO()))  # the script's per-iteration tables
            Logger.dump = marked
            try:
                mappo.main(args)
            finally:
                Logger.dump = dump
        with open(Path(runs_dir) / "p" / "progress.csv") as f:
            rows = list(csv.DictReader(f))
    # per-iteration differences of the timers, the first iteration left out
    keys = ("env", "actor", "critic", "actor_fwd", "critic_fwd")
    per_iter = [{k: marks[i].get(k, 0.0) - marks[i - 1].get(k, 0.0) for k in keys} for i in range(1, len(marks))]
    rollout = [float(r["time/rollout_s"]) for r in rows[1:]]
    update = [float(r["time/update_s"]) for r in rows[1:]]
    med = {k: statistics.median(p[k] for p in per_iter) for k in keys}
    med["rollout"], med["update"] = statistics.median(rollout), statistics.median(update)
    med["sps"] = statistics.median(float(r["charts/SPS"]) for r in rows[1:])
    med["vec_env"] = vec_env.__name__
    return med


def update_gflop(env: str, epochs: int = 5) -> tuple[float, int]:
    """(GFLOP of one MAPPO PS update at the paper's shape, agent-steps per update): 2 FLOP per
    multiply-add, forward plus a backward of twice its cost; the default networks (the MLP critic)."""
    spec = EnvSpec.of(make_array_env(env))
    actor = RecurrentActor(spec.obs_dim, spec.n_agents, spec.action_dim, spec.discrete)
    critic = Critic(spec.state_dim, spec.n_agents)
    per_agent = sum(layer.weight[0].numel() for layer in agent_layers(actor).values())  # actor, per agent-step
    per_agent += critic.net[3].weight.numel() + critic.net[5].weight.numel()  # the critic after its first layer
    per_state = critic.net[1].weight.numel()  # the critic's first layer runs once per state
    shape = PAPER_SHAPE[envs.is_mamujoco(env)]
    steps = int(shape[1]) * int(shape[3])
    macs = epochs * steps * (spec.n_agents * per_agent + per_state)
    return 2 * 3 * macs / 1e9, steps * spec.n_agents


def matmul_gflops(rows: int, repeats: int = 20) -> float:
    """GFLOP/s of one (rows x 64) @ (64 x 192) matmul (a GRU projection of the update) on one thread."""
    a, b = torch.randn(rows, 64), torch.randn(64, 192)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - start)
    return 2 * rows * 64 * 192 / statistics.median(times) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["walker3x2", "halfcheetah2x3", "3m", "MMM2"])
    parser.add_argument("--iterations", type=int, default=4, help="iterations per env (the first is left out)")
    parser.add_argument("--flags", default="", help="more flags for the script, e.g. --flags='--rank 8'")
    opts = parser.parse_args()
    if opts.iterations < 2:
        sys.exit("error: --iterations must be >= 2 (the first is warm-up)")
    torch.set_num_threads(1)
    print("| env | vec env | SPS | rollout s | env | actor | critic | rest of rollout | update s | "
          "forward passes | backward, Adam, rest |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    updates = []
    for env in opts.envs:
        m = profile(env, opts.iterations, shlex.split(opts.flags))
        updates.append((env, m["update"]))
        rest = m["rollout"] - m["env"] - m["actor"] - m["critic"]
        forward = m["actor_fwd"] + m["critic_fwd"]

        def share(x: float, of: float) -> str:
            return f"{x:.2f} ({100 * x / of:.0f}%)"

        print(f"| {env} | {m['vec_env']} | {m['sps']:.0f} | {m['rollout']:.2f} | {share(m['env'], m['rollout'])} | "
              f"{share(m['actor'], m['rollout'])} | {share(m['critic'], m['rollout'])} | {share(rest, m['rollout'])} | "
              f"{m['update']:.2f} | {share(forward, m['update'])} | {share(m['update'] - forward, m['update'])} |",
              flush=True)

    print("\n| env | agent-steps per update | update GFLOP | update s | update GFLOP/s | matmul GFLOP/s | share |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for env, update_s in updates:
        gflop, rows = update_gflop(env)
        peak = matmul_gflops(rows // 10)  # the update's GRU step: one chunk step of every chunk and agent
        print(f"| {env} | {rows:,} | {gflop:.1f} | {update_s:.2f} | {gflop / update_s:.1f} | {peak:.1f} | "
              f"{100 * gflop / update_s / peak:.0f}% |", flush=True)


if __name__ == "__main__":
    main()
