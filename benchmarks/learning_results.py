"""Reproduce the learning results of docs/results.md: the final greedy evaluation of each method over
seeds, and learning curves (eval return or win rate against env steps, mean and a +-1 std band over seeds).

    # MAPPO PS / PS+LoRA, 3 seeds, 1M steps:
    python benchmarks/learning_results.py --jobs 2 --plot docs/benchmarks/learning_mamujoco/learning_curves.png
    python benchmarks/learning_results.py --algos a2po --envs walker3x2 --total-timesteps 200000
    python benchmarks/learning_results.py --runs-dir runs/clip --extra-flags=--no-squash-actions
    python benchmarks/learning_results.py --table-only                         # only read finished runs

Each cell is `python algos/<algo>_lora.py --env ENV --seed S --total-timesteps B ...` with the
scripts' default hyperparameters plus `--extra-flags`. The default budget B is the scripts' own
default: 1M env steps on MaMuJoCo, 500k on combat maps. Runs live in
`<runs-dir>/<env>__<algo>__<method>__<seed>__<B/1000>k`. Finished runs are reused, and unfinished
ones are resumed, so an interrupted grid picks up where it stopped (`benchmarks/grid.py` runs the
cells; `benchmarks/reproduce.py` runs the paper's grids on the same machinery).

The LoRA methods follow the paper's two-step recipe when their base method is in the grid: the
base run (PS for PS+LoRA, SePS for SePS+LoRA) first trains to the scripts' default switch step and
keeps that checkpoint (`switch_<step>/` in its folder), then continues to B. The LoRA run starts
from that same checkpoint (`--pretrained`) and trains B - switch steps more, so both see the same
phase-1 policy and the same total env steps; its curve is drawn from the switch step on.

The table reports the last evaluation (10 greedy episodes with merged adapters): episodic return
on MaMuJoCo, win rate on combat maps, as mean +- std over seeds followed by each seed's value.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import grid  # noqa: E402  (benchmarks/grid.py: cells, run plans, the two-step pairs)
from grid import DEFAULT_BUDGET, KEEP_SWITCH, METHODS, commands, metric, run_dir  # noqa: E402, F401  (the grid API, here too)

import envs  # noqa: E402

MAMUJOCO_ENVS = ["halfcheetah2x3", "walker3x2", "ant4x2"]


def budget_of(env: str, total_timesteps: int | None) -> int:
    return total_timesteps or DEFAULT_BUDGET[envs.is_mamujoco(env)]


class Cell(grid.Cell):
    """A cell of this grid: the scripts' default switch step and eval interval."""

    def __init__(self, opts: argparse.Namespace, algo: str, env: str, method: str, seed: int) -> None:
        budget = budget_of(env, opts.total_timesteps)
        super().__init__(opts.runs_dir, algo, env, method, seed, budget, opts.methods)


def run(cell: Cell, runs_dir: Path, extra: list[str]) -> None:
    if cell.final() is not None:
        return
    while cell.base is not None and cell.start() is None:
        time.sleep(10)  # a paired LoRA run starts from its base run's switch checkpoint
    log = runs_dir / f"{cell.path.name}.log"
    ok = grid.run_cell(cell, runs_dir, extra, log)
    print(f"{'ok ' if ok else 'FAILED'} {cell.path.name} (log: {log})", flush=True)


def table(opts: argparse.Namespace) -> str:
    budgets = {env: budget_of(env, opts.total_timesteps) for env in opts.envs}
    lines = [f"| algo | method | {' | '.join(f'{e} ({budgets[e] // 1000}k)' for e in opts.envs)} |",
             "|---|---|" + "---|" * len(opts.envs)]
    for algo in opts.algos:
        for method in opts.methods:
            cells = []
            for env in opts.envs:
                fmt = "{:.0f}" if envs.is_mamujoco(env) else "{:.2f}"
                finals = [Cell(opts, algo, env, method, s).final() for s in opts.seeds]
                values = [f[metric(env)] for f in finals if f is not None]
                seeds = " / ".join("-" if f is None else fmt.format(f[metric(env)]) for f in finals)
                cells.append(f"{fmt.format(np.mean(values))} ± {fmt.format(np.std(values))} ({seeds})"
                             if values else "-")
            lines.append(f"| {algo} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(opts: argparse.Namespace, path: Path) -> None:
    """One panel per env: mean eval curve over seeds with a +-1 std band, one line per algo/method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    fig, axes = plt.subplots(1, len(opts.envs), figsize=(4.5 * len(opts.envs), 3.4), squeeze=False)
    for ax, env in zip(axes[0], opts.envs, strict=True):
        for algo in opts.algos:
            for method in opts.methods:
                curves = [Cell(opts, algo, env, method, s).curve() for s in opts.seeds]
                curves = [c for c in curves if c]
                if not curves:
                    continue
                steps = sorted(set.intersection(*({row["step"] for row in c} for c in curves)))  # all seeds have
                values = np.array([[row[metric(env)] for row in c if row["step"] in steps] for c in curves])
                mean, std = values.mean(0), values.std(0)
                label = f"{algo} {method}" if len(opts.algos) > 1 else method
                (line,) = ax.plot(steps, mean, label=f"{label} (n={len(curves)})")
                ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set_title(env)
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1e3:.0f}k"))
        ax.set_xlabel("env steps")
        ax.set_ylabel("greedy eval " + metric(env).replace("_", " "))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["mappo"], choices=["mappo", "a2po"])
    parser.add_argument("--envs", nargs="+", default=MAMUJOCO_ENVS, help="env names of the scripts' --env")
    parser.add_argument("--methods", nargs="+", default=["ps", "ps+lora"], choices=list(METHODS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--total-timesteps", type=int, help="budget of every run (default: the scripts' default)")
    parser.add_argument("--extra-flags", default="", help="flags for every run (--extra-flags=--no-squash-actions)")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel (each on one torch thread)")
    parser.add_argument("--runs-dir", type=Path, default=Path("runs/learning_results"))
    parser.add_argument("--table-only", action="store_true", help="print the table of finished runs, run nothing")
    parser.add_argument("--plot", type=Path, help="write the learning curves to this PNG (needs the `plot` extra)")
    opts = parser.parse_args()
    n_agents = {}
    for env in opts.envs:
        try:
            n_agents[env] = len(envs.make_env(env).possible_agents)
        except ValueError as err:
            parser.error(str(err))
    opts.runs_dir.mkdir(parents=True, exist_ok=True)

    grid = [Cell(opts, a, e, m, s) for a in opts.algos for e in opts.envs for m in opts.methods for s in opts.seeds
            if not (m.startswith("seps") and n_agents[e] < 3)]  # SePS clusters need >= 3 agents
    if not opts.table_only:
        extra = shlex.split(opts.extra_flags)
        grid.sort(key=lambda cell: cell.base is not None)  # base runs first, so no paired run waits on a queued one
        with ThreadPoolExecutor(opts.jobs) as pool:
            for job in [pool.submit(run, cell, opts.runs_dir, extra) for cell in grid]:
                job.result()
    print("\n" + table(opts))
    if opts.plot:
        plot(opts, opts.plot)


if __name__ == "__main__":
    main()
