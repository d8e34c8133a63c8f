"""Reproduce the README's learning-results table: final deterministic evaluation per method, over seeds.

    python benchmarks/learning_results.py                        # the README grid (hours on 2 cores)
    python benchmarks/learning_results.py --algos mappo --envs 3m --methods ps ps+lora --seeds 1 2 3
    python benchmarks/learning_results.py --jobs 2               # runs in parallel, one torch thread each

Each run is `python algos/<algo>_lora.py --env ENV --seed S ...` with the budget below and the
scripts' default hyperparameters; finished runs (a final checkpoint in `--runs-dir`) are reused, so
an interrupted grid picks up where it stopped. The table reports the last evaluation (10 greedy
episodes with merged adapters): win rate on combat maps, episodic return on MaMuJoCo, as
mean +- std over seeds.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BUDGETS = {"3m": 200_000, "2s3z": 200_000, "halfcheetah2x3": 200_000, "walker3x2": 200_000}
METHODS = {  # name -> extra flags
    "ps": [],
    "ps+lora": ["--rank", "8"],
    "nps": ["--sharing", "nps"],
    "mtl": ["--sharing", "mtl"],
    "seps": ["--sharing", "seps"],
    "seps+lora": ["--sharing", "seps", "--rank", "8"],
}


def run_dir(runs_dir: Path, algo: str, env: str, method: str, seed: int) -> Path:
    return runs_dir / f"{env}__{algo}__{method}__{seed}"


def command(algo: str, env: str, method: str, seed: int, runs_dir: Path) -> list[str]:
    return [sys.executable, str(ROOT / "algos" / f"{algo}_lora.py"), "--env", env, "--seed", str(seed),
            "--total-timesteps", str(BUDGETS[env]), "--no-progress-bar", "--runs-dir", str(runs_dir),
            "--run-name", run_dir(runs_dir, algo, env, method, seed).name, *METHODS[method]]


def final_eval(path: Path) -> dict[str, float] | None:
    """The last row's eval metrics, if the run finished."""
    csv_path = path / "progress.csv"
    if not (path / "checkpoints" / "latest").exists() or not csv_path.exists():
        return None
    rows = [r for r in csv.DictReader(open(csv_path)) if r.get("eval/episodic_return")]
    if not rows:
        return None
    last = rows[-1]
    return {k.split("/")[1]: float(v) for k, v in last.items() if k.startswith("eval/") and v != ""}


def run(algo: str, env: str, method: str, seed: int, runs_dir: Path) -> None:
    path = run_dir(runs_dir, algo, env, method, seed)
    if final_eval(path) is not None:
        return
    log = runs_dir / f"{path.name}.log"
    with open(log, "w") as out:
        result = subprocess.run(command(algo, env, method, seed, runs_dir), stdout=out, stderr=subprocess.STDOUT)
    print(f"{'ok ' if result.returncode == 0 else 'FAILED'} {path.name} (log: {log})", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["mappo", "a2po"], choices=["mappo", "a2po"])
    parser.add_argument("--envs", nargs="+", default=list(BUDGETS), choices=list(BUDGETS))
    parser.add_argument("--methods", nargs="+", default=["ps", "ps+lora"], choices=list(METHODS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    parser.add_argument("--runs-dir", type=Path, default=Path("runs/learning_results"))
    parser.add_argument("--table-only", action="store_true", help="print the table of finished runs, run nothing")
    opts = parser.parse_args()
    opts.runs_dir.mkdir(parents=True, exist_ok=True)

    grid = [(a, e, m, s) for a in opts.algos for e in opts.envs for m in opts.methods for s in opts.seeds
            if not (m.startswith("seps") and e == "halfcheetah2x3")]  # SePS needs >= 3 agents
    if not opts.table_only:
        with ThreadPoolExecutor(opts.jobs) as pool:
            list(pool.map(lambda job: run(*job, opts.runs_dir), grid))

    print(f"\n| algo | method | {' | '.join(f'{e} ({BUDGETS[e] // 1000}k)' for e in opts.envs)} |")
    print("|---|---|" + "---|" * len(opts.envs))
    for algo in opts.algos:
        for method in opts.methods:
            cells = []
            for env in opts.envs:
                key = "win_rate" if env in ("3m", "2s3z") else "episodic_return"
                values = [r[key] for s in opts.seeds
                          if (r := final_eval(run_dir(opts.runs_dir, algo, env, method, s))) is not None]
                fmt = "{:.2f}" if key == "win_rate" else "{:.0f}"
                cells.append(f"{fmt.format(np.mean(values))} ± {fmt.format(np.std(values))} (n={len(values)})"
                             if values else "-")
            print(f"| {algo} | {method} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
