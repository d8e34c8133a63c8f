"""Helpers for the tests of the training scripts in `algos/` (files, not an installed package)."""

import csv
import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str):
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "algos" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def quick_args(script, tmp_path: Path, env: str, name: str, **overrides):
    """The script's Args with a tiny budget: 4 envs x 50 steps per iteration, a checkpoint each."""
    base = dict(
        env=env,
        total_timesteps=800,
        num_envs=4,
        num_steps=50,
        eval_interval=0,
        eval_episodes=1,
        progress_bar=False,
        runs_dir=str(tmp_path),
        run_name=name,
        save_interval=1,
    )
    return script.Args(**{**base, **overrides})


def read_csv(run_dir: Path, name: str = "progress.csv") -> list[dict]:
    with open(run_dir / name) as f:
        return list(csv.DictReader(f))


def last(rows: list[dict], key: str) -> float:
    """The last logged value of a metric."""
    return float([r[key] for r in rows if r.get(key, "") != ""][-1])


REPRODUCE_FAST = ["--poll", "0.2", "--reps", "200"]


def reproduce_cli(*args: str, timeout: int = 300, **kwargs) -> subprocess.CompletedProcess:
    """benchmarks/reproduce.py in a process, with quick polls and few bootstrap resamples."""
    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), *args, *REPRODUCE_FAST],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT, **kwargs)
