"""A grid of training runs, shared by `learning_results.py` and `reproduce.py`.

Each cell is one run of `algos/<algo>_lora.py` in `<runs-dir>/<env>__<algo>__<method>__<seed>__<B/1000>k`,
run as its own processes. A finished run (it reached its budget B) is reused, an unfinished one is
resumed, so an interrupted grid picks up where it stopped.

The LoRA methods follow the paper's two-step recipe when their base method is in the grid: the base
run (PS for PS+LoRA) stops at each switch step that a LoRA method of the grid asks for and keeps
that checkpoint (`switch_<step>/` in its folder, `auto_switch_<step>/` for `--switch-step auto`),
then continues to B. The LoRA run starts from that same checkpoint (`--pretrained`) and trains
B - switch steps more, so both share their phase-1 policy and their total env steps. For `auto`,
the base run stops at every eval until `sb3_lorasa.switch.AUTO_SWITCH` fires on its eval curve:
the same step at which a single `--switch-step auto` run would switch.

Add switch points to a grid in a fresh runs dir: a base run that has passed a switch step it never
kept cannot go back to it.
"""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from _scripts import load_script  # noqa: E402  (the scripts are files, not an installed package)

import envs  # noqa: E402  (after the path set-up, for a source checkout)
from sb3_lorasa.checkpoints import find_checkpoint  # noqa: E402
from sb3_lorasa.presets import BUDGET as PAPER_BUDGET  # noqa: E402
from sb3_lorasa.presets import paper_flags  # noqa: E402
from sb3_lorasa.switch import AUTO_SWITCH  # noqa: E402


@dataclass(frozen=True)
class Method:
    """A method of the grid: the script flags, and for a two-step LoRA method its base and switch."""

    flags: tuple[str, ...] = ()
    base: str | None = None
    """the method whose run this one starts from at the switch, when that method is in the grid"""
    switch: float | str | None = None
    """fraction of the budget, "auto", "paper" (the paper's switch step for the env, as a fraction of its
    12M-step budget: sb3_lorasa/presets.py), or None for the scripts' default switch step"""
    budget: float = 1.0
    """fraction of the grid's budget that this method's runs train for (below 1: a pilot)"""


METHODS = {
    "ps": Method(("--rank", "0")),  # spelled out: `--preset paper` gives ps the paper's rank (PS+LoRA)
    "ps+lora": Method(("--rank", "8"), base="ps"),
    "nps": Method(("--sharing", "nps")),
    "mtl": Method(("--sharing", "mtl")),
    "seps": Method(("--sharing", "seps")),
    "seps+lora": Method(("--sharing", "seps", "--rank", "8"), base="seps"),
}
DEFAULT_BUDGET = {True: 1_000_000, False: 500_000}  # the scripts' defaults, by `envs.is_mamujoco`
KEEP_SWITCH = "keep the switch checkpoint"
CHECK_AUTO = "keep the checkpoint if the auto switch fires"


def metric(env: str) -> str:
    """The eval metric of an env: episodic return on MaMuJoCo, win rate on combat maps."""
    return "episodic_return" if envs.is_mamujoco(env) else "win_rate"


def run_dir(runs_dir: Path, algo: str, env: str, method: str, seed: int, budget: int) -> Path:
    return runs_dir / f"{env}__{algo}__{method}__{seed}__{budget // 1000}k"


def step_of(checkpoint: Path) -> int:
    return int(checkpoint.name.rsplit("_", 1)[1])


def latest_step(path: Path) -> int:
    """The env step of a run's latest checkpoint (0 before its first)."""
    latest = path / "checkpoints" / "latest"
    return step_of(Path(latest.read_text().strip())) if latest.exists() else 0


def kept_switch(path: Path, target: int | str) -> Path | None:
    """The checkpoint a base run kept for a switch target: `auto_switch_<step>/` for "auto", else the
    first `switch_<step>/` at or after the target step (legs stop at the first iteration past it)."""
    if target == "auto":
        kept = sorted(path.glob("auto_switch_*"))
        return kept[0] if kept else None
    kept = sorted((p for p in path.glob("switch_*") if step_of(p) >= target), key=step_of)
    return kept[0] if kept else None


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


class Cell:
    """One run of the grid: its folder, its flags and, in a two-step pair, its base run."""

    def __init__(
        self,
        runs_dir: Path,
        algo: str,
        env: str,
        method: str,
        seed: int,
        budget: int,
        grid_methods: list[str],
        methods: dict[str, Method] = METHODS,
        eval_interval: int | None = None,
    ) -> None:
        self.algo, self.env, self.method, self.seed = algo, env, method, seed
        self.budget = round(budget * methods[method].budget)
        self.eval_interval = eval_interval
        self.flags = list(methods[method].flags)
        self.path = run_dir(runs_dir, algo, env, method, seed, self.budget)
        base = methods[method].base
        paired = base is not None and base in grid_methods
        self.base = run_dir(runs_dir, algo, env, base, seed, round(budget * methods[base].budget)) if paired else None
        self.switch = self.switch_target(methods[method].switch)
        targets = {self.switch_target(methods[m].switch) for m in grid_methods if methods[m].base == method}
        self.keeps = sorted(t for t in targets if t != "auto") + (["auto"] if "auto" in targets else [])

    @property
    def keeps_switch(self) -> bool:
        """A LoRA run of the grid starts from this run's switch checkpoint."""
        return bool(self.keeps)

    def switch_target(self, switch: float | str | None) -> int | str:
        """A switch as an env step ("auto" stays "auto"); fractions round to an eval step, so the
        paired curves share their eval steps."""
        if switch is None:
            return load_script(f"{self.algo}_lora").default_switch_step(self.env, self.budget)
        if switch == "paper":
            sharing = self.flags[self.flags.index("--sharing") + 1] if "--sharing" in self.flags else "ps"
            switch = paper_flags(self.algo, self.env, sharing)["switch_step"][0] / PAPER_BUDGET
        if switch == "auto":
            return "auto"
        if self.eval_interval:
            return max(1, round(switch * self.budget / self.eval_interval)) * self.eval_interval
        return int(switch * self.budget)

    def start(self) -> Path | None:
        """The base run's checkpoint this paired LoRA run starts from (None: not kept yet)."""
        return kept_switch(self.base, self.switch) if self.base is not None else None

    def offset(self) -> int:
        """Env steps before the run's own counter: the base run's switch step for a paired LoRA run."""
        start = self.start()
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


def commands(cell: Cell, runs_dir: Path, extra: list[str]) -> list[list[str] | str]:
    """What brings the run from where it stands to its budget, or, while its auto switch is still
    open, to its next eval (then `run_cell` asks again)."""
    script = [sys.executable, str(ROOT / "algos" / f"{cell.algo}_lora.py"), "--no-progress-bar"]
    fresh = [*script, "--env", cell.env, "--seed", str(cell.seed), "--runs-dir", str(runs_dir),
             "--run-name", cell.path.name, *cell.flags, *extra]
    own_budget = cell.budget - cell.offset()
    legs: list[list[str] | str] = []

    def leg(total: int) -> list[str]:
        started = legs or (cell.path / "checkpoints" / "latest").exists()
        return [*script, "--resume", str(cell.path), "--total-timesteps", str(total)] if started else \
            [*fresh, "--total-timesteps", str(total)]

    if cell.base is not None:
        if (cell.path / "checkpoints" / "latest").exists():
            return [leg(own_budget)]
        return [[*fresh, "--total-timesteps", str(own_budget), "--pretrained", str(cell.start())]]
    now = latest_step(cell.path)
    fixed = [t for t in cell.keeps if t != "auto" and kept_switch(cell.path, t) is None]
    if "auto" in cell.keeps and kept_switch(cell.path, "auto") is None:
        interval = cell.eval_interval or 50_000  # the scripts' default --eval-interval
        stop = min((now // interval + 1) * interval, cell.budget)
        if fixed and fixed[0] <= stop:
            return [leg(fixed[0]), KEEP_SWITCH] if now < fixed[0] else [KEEP_SWITCH]
        return [leg(stop), CHECK_AUTO]
    for target in fixed:
        legs += [leg(target), KEEP_SWITCH] if now < target else [KEEP_SWITCH]
    return [*legs, leg(own_budget)]


def keep_checkpoint(path: Path, name: str) -> None:
    """Copy a run's latest checkpoint to `<path>/<name>_<step>/` (through a temporary name)."""
    saved = find_checkpoint(path)
    kept = path / f"{name}_{step_of(saved)}"
    if not kept.exists():
        tmp = path / f".{kept.name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(saved, tmp)
        tmp.rename(kept)


def check_auto(cell: Cell) -> None:
    """Keep the checkpoint at the auto switch once the rule fires on the base run's eval curve."""
    curve = read_curve(cell.path)
    step = AUTO_SWITCH.first_switch([r["step"] for r in curve], [r[metric(cell.env)] for r in curve], cell.budget)
    if step is None:
        return
    if step != latest_step(cell.path):
        raise RuntimeError(f"{cell.path}: the auto switch fired at {step:.0f}, but that checkpoint is gone; "
                           "delete the run to redo it")
    keep_checkpoint(cell.path, "auto_switch")


def progress(cell: Cell) -> tuple[int, list[str]]:
    return latest_step(cell.path), sorted(p.name for p in cell.path.glob("*switch_*"))


# Set on a Ctrl-C of the grid (reproduce.py). The Ctrl-C reaches the running legs too (one process
# group): each saves a checkpoint and exits 0, and no cell starts another leg.
STOP = threading.Event()


def run_cell(cell: Cell, runs_dir: Path, extra: list[str], log: Path) -> bool:
    """Bring one cell to its budget (each leg its own process); False if a leg failed or the grid
    was stopped (`STOP`) before the cell finished."""
    with open(log, "a") as out:
        while cell.final() is None:
            before = progress(cell)
            for cmd in commands(cell, runs_dir, extra):
                if STOP.is_set():
                    return False
                if cmd == KEEP_SWITCH:
                    keep_checkpoint(cell.path, "switch")
                elif cmd == CHECK_AUTO:
                    check_auto(cell)
                elif subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT).returncode != 0:
                    return False
            if STOP.is_set():
                return cell.final() is not None
            if progress(cell) == before and cell.final() is None:
                print(f"{cell.path}: no progress; see {log}", file=out, flush=True)
                return False
    return True
