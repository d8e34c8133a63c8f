"""Transfer across combat maps (issue 25): a PS backbone trained on a small map A, then on a bigger
map B of its family from scratch, zero-shot, fine-tuned, or specialised with per-agent adapters.

    python benchmarks/transfer.py --plan                      # the runs and an estimated wall time
    python benchmarks/transfer.py --workers 2                 # run what is missing, write the results
    python benchmarks/transfer.py --table-only                # the results from the runs on disk
    python benchmarks/transfer.py --check                     # is docs/benchmarks/transfer/table.md fresh? (CI)
    python benchmarks/transfer.py --pairs 3m:8m --seeds 1 --budget-a 2000 --budget-b 2000 \\
        --evals-per-run 2 --eval-episodes 2 --runs-dir /tmp/transfer --out /tmp/transfer/out  # smoke run

For each pair A -> B (3m -> 8m, 2s3z -> 3s5z) and seed, MAPPO runs (the rows of `SOURCE_OF`):
    source         PS on A (`<A>__mappo__ps__<seed>__<budget>k`)
    ps (scratch)   PS on B from scratch
    zero-shot      the final A backbone evaluated greedily on B, without training (`--eval-only --env B`)
    ps fine-tuned  `--rank 0 --pretrained <source>`: phase 1 on B from the A weights, all of them trained
    ps+lora, transferred critic / fresh critic
                   `--rank 8 --pretrained <source>`: the A backbone frozen, one adapter per agent of B;
                   the critic, its optimiser and value normaliser moved along or new
                   (`--pretrained-critic transfer|fresh`: the rows behind that flag's default)
    source, no id  PS on A with `--agent-id-width 0`, then its zero-shot and PS+LoRA (fresh critic) rows:
                   the issue's question of a fixed-width id against the unit features alone
Every run uses the same sizes on A and B (`CAPS`: both maps padded to 8 allies and 8 enemies; an
agent id 8 wide unless "no id"), so the A networks run on B unchanged.

Results go to `--out` (docs/benchmarks/transfer): `transfer.json` (every finished row's eval curve on
B, what the rest is computed from), `table.md` and `curves.png` (win rate on B against env steps on B,
IQM over the seeds with its 95% CI). The table gives, per pair and row: the score (the mean of the
last 4 evals, as in benchmarks/reproduce.py) as an IQM over the seeds with its 95% CI, P(row > PS
from scratch) with its CI, the env steps on B until an eval first reached a win rate of 0.8 (the
mean over the seeds that reached it, with how many did) and the trainable actor parameters per agent
(PS rows: the shared network, which every agent trains; PS+LoRA: one agent's adapters). Evals: 32
episodes every budget / 20 steps, as in the reproduce grids.

Why not a grid of benchmarks/reproduce.py: its pairing (`Method.base`) starts a LoRA run from a
switch checkpoint of a base run on the same env, and its cells are training runs with eval curves; a
run on B from a run on A and a zero-shot eval are neither. Each training run here is a grid.py `Cell`
(its folder name, its legs, resumed where it stopped, skipped once it reached its budget); a zero-shot
result is a JSON file beside the runs, also kept.
"""

from __future__ import annotations

import argparse
import csv
import json
import shlex
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import grid  # noqa: E402  (benchmarks/grid.py)
import report  # noqa: E402  (benchmarks/report.py)
from grid import Cell, Method  # noqa: E402
from reproduce import START_S, run_seconds  # noqa: E402

import envs  # noqa: E402

PAIRS = (("3m", "8m"), ("2s3z", "3s5z"))
CAPS = ("--max-allies", "8", "--max-enemies", "8")
ID, NO_ID = ("--agent-id-width", "8"), ("--agent-id-width", "0")
BUDGETS = {"3m": 200_000, "8m": 200_000, "2s3z": 200_000, "3s5z": 300_000}  # the main grid's where it has them
# Each row and the source run it starts from (None: from scratch).
SOURCE_OF = {
    "ps (scratch)": None,
    "zero-shot": "source",
    "ps fine-tuned": "source",
    "ps+lora, transferred critic": "source",
    "ps+lora, fresh critic": "source",
    "zero-shot, no id": "source, no id",
    "ps+lora, fresh critic, no id": "source, no id",
}
ROWS = tuple(SOURCE_OF)
ZERO_SHOT_STYLE = {"zero-shot": "--", "zero-shot, no id": ":"}  # the rows evaluated, not trained; their line
WIN = 0.8
EVALS_PER_RUN, EVAL_EPISODES = 20, 32
OUT = grid.ROOT / "docs" / "benchmarks" / "transfer"
RECORD = "transfer.json"  # not runs.json: report.py --check reads those as reproduce grids
REPS = 20_000  # bootstrap resamples of the CIs, as reproduce.py's
SCRIPT = grid.ROOT / "algos" / "mappo_lora.py"


class Runs:
    """The runs of one pair and seed: `cells` (training runs by row, and the A runs "source" and
    "source, no id") and `zero_shot` (the result file of each zero-shot row)."""

    def __init__(self, runs_dir: Path, pair: tuple[str, str], seed: int, budgets: dict[str, int], evals: int) -> None:
        a, b = pair
        self.pair, self.seed = pair, seed

        def cell(env: str, method: str, flags: tuple[str, ...] = (), id_flags: tuple[str, ...] = ID) -> Cell:
            budget = budgets[env]
            return Cell(runs_dir, "mappo", env, method, seed, budget, [method],
                        {method: Method((*CAPS, *id_flags, *flags))}, eval_interval=max(budget // evals, 1))

        source, source_no_id = cell(a, "ps"), cell(a, "ps-noid", id_flags=NO_ID)
        from_a, from_a_no_id = ("--pretrained", str(source.path)), ("--pretrained", str(source_no_id.path))
        transferred, fresh = ("--pretrained-critic", "transfer"), ("--pretrained-critic", "fresh")
        self.cells = {
            "source": source,
            "source, no id": source_no_id,
            "ps (scratch)": cell(b, "ps"),
            "ps fine-tuned": cell(b, f"ps-ft-from-{a}", ("--rank", "0", *from_a, *transferred)),
            "ps+lora, transferred critic": cell(b, f"ps+lora-from-{a}", ("--rank", "8", *from_a, *transferred)),
            "ps+lora, fresh critic": cell(b, f"ps+lora-fresh-critic-from-{a}", ("--rank", "8", *from_a, *fresh)),
            "ps+lora, fresh critic, no id": cell(b, f"ps+lora-fresh-critic-noid-from-{a}",
                                                 ("--rank", "8", *from_a_no_id, *fresh), id_flags=NO_ID),
        }
        self.zero_shot = {"zero-shot": runs_dir / f"{b}__mappo__zero-shot-from-{a}__{seed}.json",
                          "zero-shot, no id": runs_dir / f"{b}__mappo__zero-shot-noid-from-{a}__{seed}.json"}


def train(cell: Cell, runs_dir: Path, extra: list[str]) -> bool:
    """Bring a training run to its budget (grid.py: skipped if it is there, resumed if it stopped)."""
    if cell.final() is not None:
        return True
    flags = ["--eval-interval", str(cell.eval_interval), *extra]
    ok = grid.run_cell(cell, runs_dir, flags, runs_dir / f"{cell.path.name}.log")
    print(f"{'done' if ok else 'FAILED'}: {cell.path.name}", flush=True)
    return ok


def evaluate_zero_shot(runs: Runs, row: str, extra: list[str]) -> bool:
    """The final A backbone on B (`--eval-only --env B`), kept as {metric: value} in its JSON file."""
    path = runs.zero_shot[row]
    if path.exists():
        return True
    source = runs.cells[SOURCE_OF[row]]
    cmd = [sys.executable, str(SCRIPT), "--eval-only", "--checkpoint", str(source.path), "--env", runs.pair[1],
           "--seed", str(runs.seed), *extra]
    done = subprocess.run(cmd, capture_output=True, text=True)
    line = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    if done.returncode != 0 or not line.startswith("eval ("):
        print(f"FAILED: zero-shot {path.name}: {done.stderr.strip() or line}", flush=True)
        return False
    result = {key: float(value) for key, value in (part.split() for part in line.split("): ", 1)[1].split(", "))}
    path.write_text(json.dumps(result, indent=1))
    print(f"done: {path.name}", flush=True)
    return True


def run_pair_seed(runs: Runs, runs_dir: Path, extra: list[str], rows: list[str]) -> bool:
    """Each source run that `rows` start from, then those rows (the scratch run goes on its own)."""
    ok = True
    for source in dict.fromkeys(SOURCE_OF[row] for row in rows if SOURCE_OF[row]):
        if not train(runs.cells[source], runs_dir, extra):
            ok = False
            continue
        for row in (r for r in rows if SOURCE_OF[r] == source):
            if row in runs.zero_shot:
                ok = evaluate_zero_shot(runs, row, extra[:2]) and ok  # extra[:2]: --eval-episodes
            else:
                ok = train(runs.cells[row], runs_dir, extra) and ok
    return ok


def steps_to(steps: list[float], wins: list[float], level: float) -> float | None:
    """The env step of the first eval at or above `level`, None if none was."""
    return next((step for step, win in zip(steps, wins, strict=True) if win >= level), None)


def trainable_per_agent(cell: Cell, env: str) -> float | None:
    """The run's last logged trainable actor parameters, per agent for adapters (see the docstring)."""
    logged = []
    for path in sorted(cell.path.glob("progress*.csv")):
        with open(path) as f:
            logged += [float(r["params/actor_trainable"]) for r in csv.DictReader(f) if r.get("params/actor_trainable")]
    if not logged:
        return None
    return logged[-1] / len(envs.make_env(env).possible_agents) if "lora" in cell.method else logged[-1]


def record(all_runs: list[Runs]) -> list[dict]:
    """Every finished row of every pair and seed: its eval curve on B and its trainable parameters
    per agent (zero-shot: one eval at step 0, nothing trained). What the table and the figure read."""
    out = []
    for runs in all_runs:
        a, b = runs.pair
        for row in ROWS:
            entry = {"a": a, "b": b, "row": row, "seed": runs.seed}
            if row in runs.zero_shot:
                if runs.zero_shot[row].exists():
                    win = json.loads(runs.zero_shot[row].read_text())["win_rate"]
                    out.append({**entry, "steps": [0], "win_rate": [win], "params": 0, "eval_interval": 1})
                continue
            cell = runs.cells[row]
            if cell.final() is None:
                continue
            curve = cell.curve()
            out.append({**entry, "steps": [r["step"] for r in curve], "win_rate": [r["win_rate"] for r in curve],
                        "params": trainable_per_agent(cell, cell.env), "eval_interval": cell.eval_interval})
    return out


def as_runs(entries: list[dict]) -> list[report.Run]:
    """The entries as report.py's runs: one "env" per pair ("3m -> 8m"), one "method" per row."""
    return [report.Run("mappo", f"{e['a']} -> {e['b']}", e["row"], e["seed"], np.array(e["steps"]),
                       np.array(e["win_rate"]), {"metric": "win_rate", "eval_interval": e["eval_interval"]})
            for e in entries]


def steps_to_win(entries: list[dict]) -> str:
    """The mean env steps on B to the first eval at WIN over the seeds that got there, with how many did."""
    reached = [step for e in entries if (step := steps_to(e["steps"], e["win_rate"], WIN)) is not None]
    mean = f"{np.mean(reached) / 1e3:.0f}k" if reached else "never"
    return f"{mean} ({len(reached)}/{len(entries)})"


def table(entries: list[dict], reps: int) -> str:
    """Per pair and row: the score's IQM with its 95% CI, P(row > PS from scratch), the steps to WIN
    and the trainable actor parameters per agent."""
    agg = report.aggregate(as_runs(entries), reps)
    lines = [f"| A -> B | row | seeds | score: IQM [95% CI] | P(row > scratch) | steps on B to {WIN} | "
             "trainable actor params per agent |", "|---|---|---|---|---|---|---|"]
    for pair in dict.fromkeys((e["a"], e["b"]) for e in entries):
        env = f"{pair[0]} -> {pair[1]}"
        of_pair = [e for e in entries if (e["a"], e["b"]) == pair]
        scratch = {e["seed"]: e for e in of_pair if e["row"] == "ps (scratch)"}
        for row in ROWS:
            done = {e["seed"]: e for e in of_pair if e["row"] == row}
            if not done:
                continue
            p = ""
            common = sorted(set(done) & set(scratch))
            if row != "ps (scratch)" and len(common) > 1:
                x, y = (np.array([report.score(d[s]["win_rate"]) for s in common]) for d in (done, scratch))
                p = report.fmt(report.improvement(x, y, reps))
            params = list(done.values())[-1]["params"]
            lines.append(f"| {env} | {row} | {len(done)} | {report.fmt(agg['mappo', env][row]['iqm'])} | {p} | "
                         f"{steps_to_win(list(done.values()))} | {'' if params is None else f'{params:.0f}'} |")
    return "\n".join(lines)


def plot(entries: list[dict], reps: int, path: Path) -> Path:
    """Win rate on B against env steps on B, IQM over the seeds with its 95% CI; zero-shot as grey lines."""
    plt = report._pyplot()
    trained = report.curves(as_runs([e for e in entries if e["row"] not in ZERO_SHOT_STYLE]), reps)
    pairs = list(dict.fromkeys(f"{e['a']} -> {e['b']}" for e in entries))
    fig, axes = report._panels(plt, len(pairs))
    for ax, env in zip(axes, pairs, strict=True):
        for row, (steps, iqm, lo, hi) in trained.get(("mappo", env), {}).items():
            (line,) = ax.plot(steps / 1e3, iqm, label=row)
            ax.fill_between(steps / 1e3, lo, hi, color=line.get_color(), alpha=0.2)
        for row, style in ZERO_SHOT_STYLE.items():
            zero = [e["win_rate"][0] for e in entries if f"{e['a']} -> {e['b']}" == env and e["row"] == row]
            if zero:
                ax.axhline(float(np.mean(zero)), color="grey", linestyle=style, label=f"{row} (mean)")
        ax.axhline(WIN, color="black", linewidth=0.5)
        ax.set(title=env, xlabel="env steps on B (k)", ylabel="greedy eval win rate (IQM, 95% CI)", ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return report._save(fig, path)


def write(entries: list[dict], reps: int, out: Path) -> None:
    """The record, the table and the figure of the benchmark into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    (out / RECORD).write_text(json.dumps({"reps": reps, "entries": entries}) + "\n")
    (out / "table.md").write_text(table(entries, reps) + "\n")
    plot(entries, reps, out / "curves.png")


def stale(out: Path) -> str | None:
    """A line if `out`'s table differs from what its record gives now (CI), None if it is fresh."""
    saved = json.loads((out / RECORD).read_text())
    if (out / "table.md").read_text() != table(saved["entries"], saved["reps"]) + "\n":
        return f"{out / 'table.md'} is stale: regenerate it with python benchmarks/transfer.py --table-only"
    return None


def plan(all_runs: list[Runs], workers: int, episodes: int, rows: tuple[str, ...] | list[str] = ROWS) -> str:
    """The runs that `rows` need (with their sources) not done yet, and an estimate of their wall time
    (reproduce.py's `SPS` and start-up)."""
    needed = set(rows) | {SOURCE_OF[row] for row in rows if SOURCE_OF[row]}
    seconds, todo, total = 0.0, [], 0
    for runs in all_runs:
        cells = [cell for name, cell in runs.cells.items() if name in needed]
        zero_shot = [path for name, path in runs.zero_shot.items() if name in needed]
        total += len(cells) + len(zero_shot)
        for cell in cells:
            if cell.final() is None:
                todo.append(cell.path.name)
                seconds += run_seconds(cell.env, cell.budget, cell.eval_interval, episodes)
        for path in zero_shot:
            if not path.exists():
                todo.append(path.name)
                seconds += START_S + episodes * 100 / 3000
    hours = seconds / 3600
    names = "\n".join(f"  {name}" for name in todo) or "  nothing"
    return (f"{total} runs, {total - len(todo)} done; to do:\n{names}\nabout {hours:.1f} worker-hours: "
            f"{hours / workers:.1f} h on {workers} workers")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", nargs="+", default=[f"{a}:{b}" for a, b in PAIRS], help="A:B map pairs")
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS), metavar="ROW",
                        help=f"the rows to run (with the source runs they need); default all: {', '.join(ROWS)}")
    parser.add_argument("--budget-a", type=int, help="env steps of the runs on A (default: BUDGETS)")
    parser.add_argument("--budget-b", type=int, help="env steps of the runs on B (default: BUDGETS)")
    parser.add_argument("--evals-per-run", type=int, default=EVALS_PER_RUN)
    parser.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES)
    parser.add_argument("--extra-flags", default="", help="flags for every training run (--extra-flags=--num-envs=16)")
    parser.add_argument("--runs-dir", type=Path, default=Path("runs/transfer"))
    parser.add_argument("--workers", type=int, default=2, help="runs at once, each on one torch thread")
    parser.add_argument("--plan", action="store_true", help="print the runs and the estimated wall time, run nothing")
    parser.add_argument("--table-only", action="store_true", help="write the results of the runs on disk, run nothing")
    parser.add_argument("--out", type=Path, default=OUT, help="where the record, table.md and curves.png go")
    parser.add_argument("--check", action="store_true", help="exit 1 if --out's table differs from its record (CI)")
    opts = parser.parse_args()
    if opts.check:
        problem = stale(opts.out)
        print(problem or f"{opts.out / 'table.md'} is up to date")
        sys.exit(1 if problem else 0)
    pairs = [tuple(p.split(":")) for p in opts.pairs]
    for pair in pairs:
        if len(pair) != 2 or not set(pair) <= set(envs.COMBAT_MAPS):
            parser.error(f"--pairs: expected A:B of combat maps, got {':'.join(pair)}")
    all_runs = []
    for a, b in pairs:
        budgets = {a: opts.budget_a or BUDGETS.get(a, 200_000), b: opts.budget_b or BUDGETS.get(b, 200_000)}
        all_runs += [Runs(opts.runs_dir, (a, b), seed, budgets, opts.evals_per_run) for seed in opts.seeds]
    if opts.plan:
        print(plan(all_runs, opts.workers, opts.eval_episodes, opts.rows))
        return
    if not opts.table_only:
        opts.runs_dir.mkdir(parents=True, exist_ok=True)
        extra = ["--eval-episodes", str(opts.eval_episodes), *shlex.split(opts.extra_flags)]
        with ThreadPoolExecutor(opts.workers) as pool:  # the long chains first
            jobs = [pool.submit(run_pair_seed, runs, opts.runs_dir, extra, opts.rows) for runs in all_runs]
            if "ps (scratch)" in opts.rows:
                jobs += [pool.submit(train, runs.cells["ps (scratch)"], opts.runs_dir, extra) for runs in all_runs]
            failed = sum(not job.result() for job in jobs)
        if failed:
            print(f"{failed} jobs failed; see the logs in {opts.runs_dir}", file=sys.stderr)
    entries = record(all_runs)
    if not entries:
        print(f"no finished runs in {opts.runs_dir}")
        return
    write(entries, REPS, opts.out)
    print(table(entries, REPS))
    print(f"wrote {opts.out}/{{{RECORD}, table.md, curves.png}}")


if __name__ == "__main__":
    main()
