"""Does a change that alters float arithmetic learn the same? Fixed-seed runs of two revisions side by side.

    python benchmarks/same_learning.py run --old 09432c3 --new 5dffc47 --out runs/same   # 12 runs, 2 at a time
    python benchmarks/same_learning.py report --out runs/same                            # the table
    python benchmarks/same_learning.py run --old A --new B --out runs/same-rc --flags="--critic recurrent"

`run` checks both revisions out as git worktrees and trains MAPPO with the scripts' defaults (their
default budget and evals; `--flags` adds flags to every run, for a change that only they reach) for
every env and seed in each, `--workers` runs at a time, old and new of one seed next to each other so
that both see the same load. Finished runs (a `final` checkpoint) are
skipped, so the same command resumes an interrupted comparison. `report` prints each run's score (the
mean of its last 4 evals, as `report.py` scores a grid), per env the IQM of each revision and
P(new > old) with its 95% bootstrap CI (`report.improvement`). The change learns the same when the
interval holds 0.5.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from grid import read_curve  # noqa: E402  (benchmarks/grid.py)
from report import _iqm, improvement, score  # noqa: E402  (benchmarks/report.py)

ROOT = Path(__file__).resolve().parents[1]


def train(tree: Path, env: str, seed: int, runs_dir: Path, name: str, flags: list[str]) -> None:
    if (runs_dir / name / "checkpoints" / "final").exists():
        return
    log = runs_dir / f"{name}.log"
    cmd = [sys.executable, str(tree / "algos" / "mappo_lora.py"), "--env", env, "--seed", str(seed),
           "--no-progress-bar", "--runs-dir", str(runs_dir), "--run-name", name, *flags]
    if (runs_dir / name / "checkpoints" / "latest").exists():
        cmd = [sys.executable, str(tree / "algos" / "mappo_lora.py"), "--resume", str(runs_dir / name)]
    with open(log, "a") as out:
        subprocess.run(cmd, cwd=tree, stdout=out, stderr=subprocess.STDOUT, check=True,
                       env={**os.environ, "PYTHONPATH": str(tree)})


def run(opts: argparse.Namespace) -> None:
    out = Path(opts.out).resolve()
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    trees = {}
    for label, rev in (("old", opts.old), ("new", opts.new)):
        tree = out / f"tree-{label}"
        if not tree.exists():
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev], check=True)
        trees[label] = tree
    jobs = [(trees[label], env, seed, f"{env}__{label}__{seed}")
            for seed in opts.seeds for env in opts.envs for label in ("old", "new")]
    with ThreadPoolExecutor(opts.workers) as pool:
        flags = shlex.split(opts.flags)
        for done in pool.map(lambda job: train(job[0], job[1], job[2], runs_dir, job[3], flags), jobs):
            del done
    print(f"runs in {runs_dir}; worktrees {', '.join(str(t) for t in trees.values())} (git worktree remove)")


def report(opts: argparse.Namespace) -> None:
    import envs

    runs_dir = Path(opts.out) / "runs"
    found: dict = {}
    last_step: dict = {}
    for path in sorted(runs_dir.glob("*__*__*")):
        if (path / "progress.csv").exists():  # a run folder, or its progress.csv kept alone
            env, label, seed = path.name.split("__")
            metric = "episodic_return" if envs.is_mamujoco(env) else "win_rate"
            curve = read_curve(path)  # its evals, across the CSVs of its resumes
            found.setdefault(env, {}).setdefault(label, {})[int(seed)] = score([row[metric] for row in curve])
            last_step[path.name] = int(curve[-1]["step"])
    print("Score: the mean of the last 4 evals; in brackets the env step of the run's last eval.\n")
    print("| env | seed | old | new |\n|---|---:|---:|---:|")
    for env, by_label in found.items():
        for seed in sorted(set(by_label.get("old", {})) | set(by_label.get("new", {}))):
            cells = []
            for label in ("old", "new"):
                value = by_label.get(label, {}).get(seed)
                cells.append("-" if value is None else f"{value:.3f} ({last_step[f'{env}__{label}__{seed}']:,})")
            print(f"| {env} | {seed} | " + " | ".join(cells) + " |")
    print("\n| env | seeds | IQM old | IQM new | P(new > old) [95% CI] |\n|---|---:|---:|---:|---|")
    for env, by_label in found.items():
        seeds = sorted(set(by_label.get("old", {})) & set(by_label.get("new", {})))
        if not seeds:
            continue
        old, new = (np.array([by_label[label][s] for s in seeds]) for label in ("old", "new"))
        p, low, high = improvement(new, old, reps=20_000)
        iqm_old, iqm_new = (float(_iqm(x[None, :, None])[0]) for x in (old, new))
        print(f"| {env} | {len(seeds)} | {iqm_old:.3f} | {iqm_new:.3f} | {p:.2f} [{low:.2f}, {high:.2f}] |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train both revisions")
    r.add_argument("--old", required=True, help="git revision before the change")
    r.add_argument("--new", required=True, help="git revision with the change")
    r.add_argument("--envs", nargs="+", default=["halfcheetah2x3", "3m"])
    r.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--out", required=True, help="folder for the worktrees and the runs")
    r.add_argument("--flags", default="", help="more flags for every run, e.g. --flags='--critic recurrent'")
    rep = sub.add_parser("report", help="print the scores and P(new > old)")
    rep.add_argument("--out", required=True)
    opts = parser.parse_args()
    run(opts) if opts.command == "run" else report(opts)


if __name__ == "__main__":
    main()
