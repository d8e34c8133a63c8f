"""The grid logic of benchmarks/learning_results.py: run plans, the two-step PS -> PS+LoRA pairs, reading curves."""

import argparse
import importlib.util
import sys
from pathlib import Path

from _scripts import ROOT

spec = importlib.util.spec_from_file_location("learning_results", ROOT / "benchmarks" / "learning_results.py")
lr = importlib.util.module_from_spec(spec)
sys.modules["learning_results"] = lr
spec.loader.exec_module(lr)


def grid_opts(tmp_path: Path, methods=("ps", "ps+lora")) -> argparse.Namespace:
    return argparse.Namespace(runs_dir=tmp_path, methods=list(methods), total_timesteps=10_000)


def write_run(path: Path, steps: list[int], returns: list[float]) -> None:
    """A run folder as the scripts leave it: a CSV with eval rows and a `latest` checkpoint pointer."""
    (path / "checkpoints").mkdir(parents=True)
    (path / "checkpoints" / "latest").write_text(f"step_{steps[-1]:012d}")
    lines = ["time/total_timesteps,eval/episodic_return,losses/value_loss"]
    lines += [f"{s},{r},0.5" for s, r in zip(steps, returns, strict=True)]
    lines.insert(1, "1000,,0.7")  # an iteration without an evaluation
    (path / "progress.csv").write_text("\n".join(lines) + "\n")


def flag(cmd: list[str], name: str) -> str:
    return cmd[cmd.index(name) + 1]


def test_base_run_stops_at_the_switch_keeps_it_then_continues(tmp_path):
    cell = lr.Cell(grid_opts(tmp_path), "mappo", "walker3x2", "ps", 1)
    assert cell.switch == 3_000 and cell.keeps_switch  # 30% of the 10k budget
    first, keep, rest = lr.commands(cell, tmp_path, [])
    assert flag(first, "--total-timesteps") == "3000" and "--pretrained" not in first
    assert keep == lr.KEEP_SWITCH
    assert flag(rest, "--resume") == str(cell.path) and flag(rest, "--total-timesteps") == "10000"

    alone = lr.Cell(grid_opts(tmp_path, methods=("ps",)), "mappo", "walker3x2", "ps", 1)
    (only,) = lr.commands(alone, tmp_path, ["--num-envs", "2"])
    assert flag(only, "--total-timesteps") == "10000" and flag(only, "--num-envs") == "2"


def test_lora_run_starts_from_the_base_runs_switch_checkpoint(tmp_path):
    opts = grid_opts(tmp_path)
    base = lr.Cell(opts, "mappo", "walker3x2", "ps", 2)
    lora = lr.Cell(opts, "mappo", "walker3x2", "ps+lora", 2)
    assert lora.base == base.path and not lora.keeps_switch
    (base.path / "switch_3200").mkdir(parents=True)  # the first leg ended at the iteration after 3000
    (cmd,) = lr.commands(lora, tmp_path, [])
    assert flag(cmd, "--pretrained") == str(base.path / "switch_3200")
    assert flag(cmd, "--total-timesteps") == "6800"  # equal total env steps: 3200 + 6800
    assert flag(cmd, "--rank") == "8"

    write_run(lora.path, [2_000, 6_800], [10.0, 20.0])
    assert [row["step"] for row in lora.curve()] == [5_200, 10_000]  # drawn from the switch step on
    write_run(base.path, [1_600, 3_200], [1.0, 5.0])
    curve = lora.curve()  # now it starts with the base run's evaluation of the policy it starts from
    assert [(row["step"], row["episodic_return"]) for row in curve] == [(3_200, 5.0), (5_200, 10.0), (10_000, 20.0)]
    assert lora.final() == {"step": 10_000, "episodic_return": 20.0}
    (resume,) = lr.commands(lora, tmp_path, [])
    assert flag(resume, "--resume") == str(lora.path) and flag(resume, "--total-timesteps") == "6800"


def test_final_needs_the_whole_budget(tmp_path):
    cell = lr.Cell(grid_opts(tmp_path, methods=("ps",)), "mappo", "halfcheetah2x3", "ps", 1)
    assert cell.final() is None
    write_run(cell.path, [5_000], [1.0])
    assert cell.final() is None  # stopped halfway: resumed, not reused
    (cmd,) = lr.commands(cell, tmp_path, [])
    assert flag(cmd, "--resume") == str(cell.path)
    cell.path.joinpath("progress_resumed_at_5000.csv").write_text(
        "time/total_timesteps,eval/episodic_return\n10000,3.5\n"
    )
    assert [row["step"] for row in cell.curve()] == [5_000, 10_000]
    assert cell.final()["episodic_return"] == 3.5


def test_table_reports_mean_std_and_each_seed(tmp_path):
    opts = argparse.Namespace(
        runs_dir=tmp_path, methods=["ps"], total_timesteps=10_000, algos=["mappo"], envs=["3m"], seeds=[1, 2, 3]
    )
    for seed, win in ((1, 0.5), (2, 1.0)):
        path = lr.run_dir(tmp_path, "mappo", "3m", "ps", seed, 10_000)
        (path / "checkpoints").mkdir(parents=True)
        (path / "checkpoints" / "latest").write_text("step_000000010000")
        path.joinpath("progress.csv").write_text(
            f"time/total_timesteps,eval/episodic_return,eval/win_rate\n10000,5.0,{win}\n"
        )
    assert lr.table(opts).splitlines()[-1] == "| mappo | ps | 0.75 ± 0.25 (0.50 / 1.00 / -) |"
