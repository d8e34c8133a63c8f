"""Training SPS of this checkout against another git revision, measured side by side.

    python benchmarks/speed_vs_revision.py --rev 5b91d79                      # halfcheetah2x3, MAPPO PS
    python benchmarks/speed_vs_revision.py --rev HEAD~3 --env 3m --rounds 5 --flags="--rank 8"

The other revision is checked out with `git worktree` into a temporary folder. Each round runs the
same short training command (`algos/<algo>_lora.py`, one torch thread, no evaluation until the
end) once in each tree, alternating which goes first, so both see the same machine load. A run's
SPS is the median `charts/SPS` of its iterations (the first one, which includes start-up, is
left out). The table prints each round's SPS and the ratio this checkout / other revision, and
the median ratio over rounds.
"""

from __future__ import annotations

import argparse
import csv
import shlex
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def training_sps(tree: Path, algo: str, env: str, steps: int, flags: list[str], runs_dir: Path, name: str) -> float:
    cmd = [sys.executable, str(tree / "algos" / f"{algo}_lora.py"), "--env", env, "--total-timesteps", str(steps),
           "--eval-interval", "0", "--eval-episodes", "1", "--save-interval", str(10**9), "--no-progress-bar",
           "--runs-dir", str(runs_dir), "--run-name", name, *flags]
    result = subprocess.run(cmd, cwd=tree, capture_output=True, text=True)
    if result.returncode != 0:
        sys.exit(f"error: {tree.name}: {' '.join(cmd)} failed:\n{result.stderr[-2000:]}")
    with open(runs_dir / name / "progress.csv") as f:
        sps = [float(row["charts/SPS"]) for row in csv.DictReader(f)]
    return statistics.median(sps[1:] or sps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rev", required=True, help="the git revision to compare with")
    parser.add_argument("--algo", default="mappo", choices=["mappo", "a2po"])
    parser.add_argument("--env", default="halfcheetah2x3")
    parser.add_argument("--steps", type=int, default=24_000, help="env steps of each training run")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--flags", default="", help="more flags for both runs, e.g. --flags='--rank 8'")
    opts = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        other = Path(tmp) / "other"
        added = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(other), opts.rev],
                               capture_output=True, text=True)
        if added.returncode != 0:
            sys.exit(f"error: cannot check out revision {opts.rev!r}: {added.stderr.strip()}")
        try:
            rows = []
            for r in range(opts.rounds):
                trees = [("this", ROOT), ("other", other)]
                sps = {}
                for label, tree in trees if r % 2 == 0 else trees[::-1]:
                    sps[label] = training_sps(tree, opts.algo, opts.env, opts.steps, shlex.split(opts.flags),
                                              Path(tmp) / "runs", f"{label}_{r}")
                rows.append((sps["this"], sps["other"]))
                print(f"round {r + 1}: this {sps['this']:.0f} SPS, {opts.rev} {sps['other']:.0f} SPS", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(other)], capture_output=True)

    print(f"\n{opts.algo} on {opts.env}, {opts.steps} steps per run {opts.flags}".rstrip())
    print(f"| round | this checkout (SPS) | {opts.rev} (SPS) | ratio |")
    print("|---:|---:|---:|---:|")
    for r, (this, rev) in enumerate(rows, 1):
        print(f"| {r} | {this:.0f} | {rev:.0f} | {this / rev:.2f}x |")
    print(f"\nmedian ratio this / {opts.rev}: {statistics.median(t / o for t, o in rows):.2f}x")


if __name__ == "__main__":
    main()
