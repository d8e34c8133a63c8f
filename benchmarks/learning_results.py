"""Reproduce the README's learning results: the final greedy evaluation of each method over seeds,
and learning curves (eval return or win rate against env steps, mean and a +-1 std band over seeds).

    python benchmarks/learning_results.py --jobs 2 --plot mamujoco_curves.png   # MAPPO PS / PS+LoRA, 3 seeds, 1M steps
    python benchmarks/learning_results.py --algos a2po --envs walker3x2 --total-timesteps 200000
    python benchmarks/learning_results.py --runs-dir runs/clip --extra-flags=--no-squash-actions
    python benchmarks/learning_results.py --table-only                         # only read finished runs

Each cell is `python algos/<algo>_lora.py --env ENV --seed S --total-timesteps B ...` with the
scripts' default hyperparameters plus `--extra-flags`. The default budget B is the scripts' own
default: 1M env steps on MaMuJoCo, 500k on combat maps. Runs live in
`<runs-dir>/<env>__<algo>__<method>__<seed>__<B/1000>k`. Finished runs are reused, and unfinished
ones are resumed, so an interrupted grid picks up where it stopped.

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
import csv
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from _scripts import load_script  # noqa: E402  (the scripts are files, not an installed package)

import envs  # noqa: E402  (after the path set-up, for a source checkout)
from sb3_lorasa.common import find_checkpoint  # noqa: E402

MAMUJOCO_ENVS = ["halfcheetah2x3", "walker3x2", "ant4x2"]
DEFAULT_BUDGET = {True: 1_000_000, False: 500_000}  # the scripts' defaults, by `envs.is_mamujoco`
METHODS = {  # name -> extra flags
    "ps": [],
    "ps+lora": ["--rank", "8"],
    "nps": ["--sharing", "nps"],
    "mtl": ["--sharing", "mtl"],
    "seps": ["--sharing", "seps"],
    "seps+lora": ["--sharing", "seps", "--rank", "8"],
}


def budget_of(env: str, total_timesteps: int | None) -> int:
    return total_timesteps or DEFAULT_BUDGET[envs.is_mamujoco(env)]


def switch_step(algo: str, env: str, budget: int) -> int:
    """The training script's default switch step."""
    return load_script(f"{algo}_lora").default_switch_step(env, budget)


def run_dir(runs_dir: Path, algo: str, env: str, method: str, seed: int, budget: int) -> Path:
    return runs_dir / f"{env}__{algo}__{method}__{seed}__{budget // 1000}k"


def switch_checkpoint(path: Path) -> Path | None:
    """The checkpoint a base run kept at its switch step, `switch_<step>/` in its folder."""
    kept = sorted(path.glob("switch_*"))
    return kept[0] if kept else None


def step_of(checkpoint: Path) -> int:
    return int(checkpoint.name.rsplit("_", 1)[1])


class Cell:
    """One run of the grid: its folder and, in a two-step pair, its base run."""

    def __init__(self, opts: argparse.Namespace, algo: str, env: str, method: str, seed: int) -> None:
        self.algo, self.env, self.method, self.seed = algo, env, method, seed
        self.budget = budget_of(env, opts.total_timesteps)
        self.path = run_dir(opts.runs_dir, algo, env, method, seed, self.budget)
        base = method.removesuffix("+lora")
        paired = base != method and base in opts.methods
        self.base = run_dir(opts.runs_dir, algo, env, base, seed, self.budget) if paired else None
        self.keeps_switch = method + "+lora" in opts.methods  # a LoRA run will start from this run's switch
        self.switch = switch_step(algo, env, self.budget)

    def offset(self) -> int:
        """Env steps before the run's own counter: the base run's switch step for a paired LoRA run."""
        start = switch_checkpoint(self.base) if self.base is not None else None
        return step_of(start) if start is not None else 0

    def curve(self) -> list[dict[str, float]]:
        """Every evaluation of the run, in total env steps; a paired LoRA run's curve starts with
        its base run's evaluation at the switch step, the policy it starts from."""
        offset = self.offset()
        start = [row for row in read_curve(self.base) if row["step"] == offset] if offset else []
        return start + read_curve(self.path, offset)

    def final(self) -> dict[str, float] | None:
        """The last evaluation, if the run reached its budget."""
        curve = self.curve() if (self.path / "checkpoints" / "latest").exists() else []
        return curve[-1] if curve and curve[-1]["step"] >= self.budget else None


def read_curve(path: Path, offset: int = 0) -> list[dict[str, float]]:
    """The evaluations of a run folder in step order (plus `offset`), across its resumed CSV files."""

    def started_at(csv_path: Path) -> int:  # progress.csv, then progress_resumed_at_<step>.csv
        return int(csv_path.stem.rsplit("_", 1)[1]) if "resumed" in csv_path.stem else 0

    rows = []
    for csv_path in sorted(path.glob("progress*.csv"), key=started_at):
        with open(csv_path) as f:
            for row in csv.DictReader(f):
                if row.get("eval/episodic_return"):
                    entry = {k.split("/")[1]: float(v) for k, v in row.items() if k.startswith("eval/") and v}
                    rows.append({"step": float(row["time/total_timesteps"]) + offset, **entry})
    return rows


KEEP_SWITCH = "keep the switch checkpoint"


def commands(cell: Cell, runs_dir: Path, extra: list[str]) -> list[list[str] | str]:
    """What brings the run from where it stands to its budget."""
    script = [sys.executable, str(ROOT / "algos" / f"{cell.algo}_lora.py"), "--no-progress-bar"]
    fresh = [*script, "--env", cell.env, "--seed", str(cell.seed), "--runs-dir", str(runs_dir),
             "--run-name", cell.path.name, *METHODS[cell.method], *extra]
    started = (cell.path / "checkpoints" / "latest").exists()
    own_budget = cell.budget - cell.offset()

    def resume(total: int) -> list[str]:
        return [*script, "--resume", str(cell.path), "--total-timesteps", str(total)]

    if cell.base is not None:
        pretrained = ["--pretrained", str(switch_checkpoint(cell.base))]
        return [resume(own_budget) if started else [*fresh, "--total-timesteps", str(own_budget), *pretrained]]
    if not cell.keeps_switch or switch_checkpoint(cell.path) is not None:
        return [resume(own_budget) if started else [*fresh, "--total-timesteps", str(own_budget)]]
    first = resume(cell.switch) if started else [*fresh, "--total-timesteps", str(cell.switch)]
    return [first, KEEP_SWITCH, resume(own_budget)]


def run(cell: Cell, runs_dir: Path, extra: list[str]) -> None:
    if cell.final() is not None:
        return
    while cell.base is not None and switch_checkpoint(cell.base) is None:
        time.sleep(10)  # a paired LoRA run starts from its base run's switch checkpoint
    log = runs_dir / f"{cell.path.name}.log"
    ok = True
    with open(log, "a") as out:
        for cmd in commands(cell, runs_dir, extra):
            if cmd == KEEP_SWITCH:
                saved = find_checkpoint(cell.path)  # the first leg's last checkpoint: at the switch step
                if switch_checkpoint(cell.path) is None:
                    shutil.copytree(saved, cell.path / f"switch_{step_of(saved)}")
            elif subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT).returncode != 0:
                ok = False
                break
    print(f"{'ok ' if ok else 'FAILED'} {cell.path.name} (log: {log})", flush=True)


def metric(env: str) -> str:
    return "episodic_return" if envs.is_mamujoco(env) else "win_rate"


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
