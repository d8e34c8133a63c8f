"""Reproduce the paper's claims at laptop scale: run a grid of training runs, aggregate as rliable does,
draw the figures and print the claims table.

    python benchmarks/reproduce.py --grid smoke                   # the test suite's run, under a minute
    python benchmarks/reproduce.py --grid main --workers 2        # about 3.3 h on 2 cores (see Sizing)
    python benchmarks/reproduce.py --grid ranks --workers 2       # about 25 min
    python benchmarks/reproduce.py --grid switch --workers 2      # about 65 min
    python benchmarks/reproduce.py --grid layers --workers 2      # about 20 min
    python benchmarks/reproduce.py --grid main --algos a2po --envs 2s3z walker3x2   # A2PO, about 1.7 h
    python benchmarks/reproduce.py --grid beyond --workers 2      # docs/phase2.md's options: 4.4 h from scratch
    python benchmarks/reproduce.py --envs 2s3z --methods ps ps+lora --seeds 1 2 3 --total-timesteps 200000
    python benchmarks/reproduce.py --grid paper --workers 2       # the paper's settings at 12M (--plan: 17 h)
    python benchmarks/reproduce.py --grid main --plan             # the cells and an estimated wall time
    python benchmarks/reproduce.py --grid main --plots-only       # figures and claims from results on disk
    python benchmarks/reproduce.py --grid main --reuse docs/benchmarks/main   # only the cells not yet published

The paper's full grid (12M env steps, 5 seeds) on a Slurm cluster, one job per cell in job arrays:

    python benchmarks/reproduce.py --grid main --total-timesteps 12000000 --launcher slurm \\
        --partition cpu --time 2880 --cpus 2 --runs-dir runs/paper

Needs the `repro` extra: `pip install -e '.[repro]'` (submitit, matplotlib).

Cells. Each cell (algo, env, method, seed) is its own processes of `algos/<algo>_lora.py` in
`<runs-dir>/<env>__<algo>__<method>__<seed>__<B/1000>k` (benchmarks/grid.py, shared with
learning_results.py). Finished cells are reused and unfinished ones resumed, so an interrupted grid
picks up where it stopped. With `--launcher local` (the default) `--workers` cells run at once, each
on one torch thread; with `--launcher slurm` submitit submits the cells that can start as one job
array, and a paired LoRA cell in a later array once its base run has kept its switch checkpoint.
Keep this process running (in tmux on a login node): it schedules and shows the progress bar.

The fair LoRA protocol (the paper's two-step recipe). For each seed, one PS run trains to the switch
step and keeps that checkpoint; from it PS continues (`--resume` with the full budget) and PS+LoRA
starts (`--pretrained`), so both share the phase-1 policy and are compared at equal total env steps.
NPS, MTL and SePS run from scratch with the same budget. `ps+lora` switches at the scripts' default
(30% of the budget on these envs); the switch grid compares 10/30/50/70% and `--switch-step auto`
(sb3_lorasa/switch.py) from the same PS runs.

Evaluation and score. Every cell evaluates greedily (adapters merged) every B/20 env steps, on 32
episodes on combat maps (win rate) and 10 on MaMuJoCo (return), as in the paper's tables. One eval
is noisy (a Walker 3x2 run measured 486, 138, 512, 446 at 700k-1M), so the **score of a run is the
mean of its last 4 evals** (the last 20% of training; fewer when a run has fewer evals); the final
eval is reported only beside it. Each cell writes `marl_eval.json` in its run folder, in marl-eval's
layout (env -> task -> algorithm -> seed -> step_<i> -> metrics, plus `absolute_metrics` holding
the score), and `cell.json` (budget, switch step, trainable actor parameters, median training SPS).
All cells merge into `<out>/marl_eval.json` (`--out`, by default docs/benchmarks/<grid>, which the docs pages
include).

Aggregation (benchmarks/report.py): per env and method, the IQM and mean of the scores over seeds
with 95% stratified-bootstrap CIs (rliable's), the probability of improvement of PS+LoRA over PS, NPS
and MTL and of SePS+LoRA over SePS, learning curves (IQM and CI per eval step) and the claims table with a verdict each.

Sizing of the main grid (about 2.5 h of wall time on the 2-core machine, 2 workers). Measured MAPPO
PS training SPS on one thread (8 envs, machine at load 4-5, so unloaded it is about 1.4x higher):
2s3z 724, 3s5z 720, walker3x2 616, halfcheetah2x3 1958; `SPS` below holds the unloaded estimates.
Per env, 5 seeds cost PS B + PS+LoRA 0.7 B (from the 30% switch) + NPS B (at about 1.05x the cost),
about 13.75 B env steps, plus the evals (20 per run) and about 5 s of start-up per process. Budgets
that reach a competent PS policy within that: 2s3z 200k (a PS seed had 0.7 wins at 200k and 1.0 at
300k), 3s5z 300k (more units; PS is still climbing there, about 0.6 wins at 300k), halfcheetah2x3
300k (the slow test reaches a return of about 1900 there), walker3x2 300k (the slowest env per
step; PS reaches about 500 at 500k, so Walker is the least converged of the four and its verdicts
the weakest). That is about 12-15 k worker-seconds of training plus about 3 k of evals: 2.1-2.5 h
on 2 workers (`--plan` said 2.2 h; that grid took 2 h 9 min). With MTL, SePS and SePS+LoRA
added (SePS on the envs with 3+ agents) the main grid has 110 cells, and `--plan` says 4.2 h.
The ablations run 3 seeds on one env each: ranks on 2s3z, layers on halfcheetah2x3, the switch on
walker3x2 and 2s3z. `--plan` prints the estimate of any grid from `SPS` (`PRESET_SPS` for runs with
`--preset`); with the SPS remeasured on 2026-12-21 after the throughput work it says 3.3 h for the
main grid. Checked against 12 runs at the scripts' defaults, two at a time (docs/benchmarks/throughput):
on an otherwise idle machine a halfcheetah2x3 run of 1M steps took 8.4-8.7 minutes against its
estimate of 8.3, a 3m run of 500k 2.4-2.6 minutes against 2.3.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import grid  # noqa: E402  (benchmarks/grid.py)
from grid import DEFAULT_BUDGET, METHODS, Cell, Method, metric  # noqa: E402
from report import identity, score  # noqa: E402  (benchmarks/report.py; matplotlib loads only when used)

import envs  # noqa: E402
from sb3_lorasa.checkpoints import ENVS_FILE  # noqa: E402

SCRIPT = Path(__file__).resolve()
RANKS = {2: "ps+lora-r2", 4: "ps+lora-r4", 8: "ps+lora", 16: "ps+lora-r16", 32: "ps+lora-r32"}
SWITCHES = {0.1: "ps+lora@0.1", 0.3: "ps+lora@0.3", 0.5: "ps+lora@0.5", 0.7: "ps+lora@0.7", "auto": "ps+lora@auto"}
LAYERS = {"all layers": "ps+lora", "head only": "ps+lora-head", "GRU only": "ps+lora-gru",
          "fc layers only": "ps+lora-fc"}  # the paper's placement ablation
LAYER_FLAGS = {"ps+lora-head": ("head",), "ps+lora-gru": ("gru.input_proj", "gru.hidden_proj"),
               "ps+lora-fc": ("fc1", "fc2", "fc3", "fc6")}
# The phase-2 ablation: today's phase 2 (before the authors' options existed), each of the authors'
# choices alone, and all of them (`--ratio per-dim` only on MaMuJoCo, `--lora-learning-rate None`
# only on combat maps, where the PS rate differs from 3e-4). Every row spells out all its options.
PHASE2_TODAY = {"--rank": "8", "--lora-init": "peft", "--lora-full-rank": "none", "--lora-learning-rate": "3e-4",
                "--ratio": "joint"}
PHASE2_OPTIONS = {
    "lora-today": {},
    "lora-authors-init": {"--lora-init": "authors"},
    "lora-full-std": {"--lora-full-rank": "std"},
    "lora-full-narrow": {"--lora-full-rank": "narrow"},
    "lora-ps-lr": {"--lora-learning-rate": "None"},
    "lora-per-dim": {"--ratio": "per-dim"},
    "lora-authors": {"--lora-init": "authors", "--lora-full-rank": "narrow", "--lora-learning-rate": "None"},
}
PHASE2 = {"today's": "lora-today", "A = 0 init": "lora-authors-init", "full-rank std": "lora-full-std",
          "full-rank std + head": "lora-full-narrow", "PS lr": "lora-ps-lr", "per-dim ratio": "lora-per-dim",
          "all of the authors'": "lora-authors"}


def phase2_flags(options: dict[str, str]) -> tuple[str, ...]:
    """Today's options with `options` over them, as script flags; `--ratio joint` is left out, as it is
    the default and A2PO has no `--ratio`, so the rows other than per-dim also run with A2PO."""
    flags = {**PHASE2_TODAY, **options}
    if flags["--ratio"] == "joint":
        del flags["--ratio"]
    return tuple(x for item in flags.items() for x in item)


# Beyond the paper (docs/phase2.md): each option of sb3_lorasa/beyond.py and adaptive_rank.py on top of the
# authors' phase 2 (the `lora-authors` row, today's default, so the phase-2 grids' finished cells are reused).
# K = 10 is a first guess, not tuned: 35 blocks of the 700k-step MaMuJoCo phase 2, 26 of 3s5z's 210k.
BEYOND_OPTIONS = {
    "lora-alternate": ("--alternate", "10"),
    "lora-bias": ("--lora-bias",),
    "lora-critic-frozen": ("--lora-critic", "frozen"),
    "lora-critic-trained": ("--lora-critic", "trained"),
    # AdaLoRA-style rank per agent and layer: rank 8 pruned to a mean of 4 (half the singular values), a first guess
    "lora-adaptive-rank": ("--lora-target-rank", "4"),
}

ALL_METHODS: dict[str, Method] = {
    **METHODS,
    **{name: Method(phase2_flags(options), base="ps") for name, options in PHASE2_OPTIONS.items()},
    **{name: Method(phase2_flags(PHASE2_OPTIONS["lora-authors"]) + flags, base="ps")
       for name, flags in BEYOND_OPTIONS.items()},
    **{name: Method(("--rank", str(r)), base="ps") for r, name in RANKS.items() if name != "ps+lora"},
    **{name: Method(("--rank", "8"), base="ps", switch=s) for s, name in SWITCHES.items()},
    **{name: Method(("--rank", "8", "--lora-layers", *layers), base="ps") for name, layers in LAYER_FLAGS.items()},
    "ps-pilot": Method(("--rank", "0"), budget=0.25),  # a quarter of the budget, to see that PS learns at all
}
BEYOND = {"PS+LoRA": "lora-authors", "alternate, K = 10": "lora-alternate", "bias and LayerNorm deltas": "lora-bias",
          "critic adapters, frozen critic": "lora-critic-frozen",
          "critic adapters, trained critic": "lora-critic-trained", "adaptive rank, mean 4": "lora-adaptive-rank"}
ABLATIONS = {"ranks": RANKS, "switch": SWITCHES, "layers": LAYERS, "phase2": PHASE2, "beyond": BEYOND}
EVALS_PER_RUN = 20
EVAL_EPISODES = {True: 10, False: 32}  # by envs.is_mamujoco, as in the paper's tables
# Training SPS of MAPPO PS on one thread at the scripts' defaults. Remeasured on 2026-12-21 (2-core AMD
# EPYC, after issue 36's critic change): halfcheetah2x3 and 3m as the medians of two runs at a time
# (docs/benchmarks/throughput), walker3x2 and 2s3z one at a time (benchmarks/train_speed.py); the
# others are the older estimates (measured at load 4-5 x 1.4; see Sizing).
SPS = {"3m": 3900, "8m": 1000, "2s3z": 3000, "3s5z": 1000, "1c3s5z": 900, "MMM": 900,
       "halfcheetah2x3": 2800, "walker3x2": 2300, "ant4x2": 700}
# With --preset paper (16 x 250 on MaMuJoCo, 10 x 320 on SMAC maps, 1 minibatch): two runs at a time,
# `python algos/mappo_lora.py --preset paper --env ENV --rank 0` for 6 iterations, the median SPS.
# walker3x2 remeasured on 2026-12-21 at 22:27 with the authors' networks the preset now sets (LayerNorm
# after every layer, recurrent critic): 1789 and 2063 (2700 with the MLP critic, 3290 with neither).
# MMM2: the grid's seed 1 PS cell on 5746398 (the recurrent critic's first layer once per state), over its
# first 316 iterations beside another run, on 2026-12-24's slower machine (AVX2 only): median 830. Before
# 5746398 the same cell ran at 1160 beside a walker3x2 cell on the day's first machine and at 700 on this
# one (its first cells, with the MLP critic and LayerNorms on the input and the GRU only: 1580).
PRESET_SPS = {"walker3x2": 1930, "MMM2": 830}
# Greedy evaluation, env steps/s: 10 episodes of a trained halfcheetah2x3 policy (1000 steps each) took
# 6.6 s; combat maps are left at the older 3000 (32 episodes of 3m took 0.8 s).
EVAL_SPS = {True: 1500, False: 3000}  # by envs.is_mamujoco
START_S = 5.0  # start-up of one script process (imports, env construction)


@dataclass
class Grid:
    envs: list[str]
    methods: list[str]
    seeds: list[int]
    budgets: dict[str, int]
    algos: list[str] = field(default_factory=lambda: ["mappo"])
    flags: list[str] = field(default_factory=list)  # for every run of the grid
    evals_per_run: int = EVALS_PER_RUN
    eval_episodes: int | None = None  # None: EVAL_EPISODES
    reps: int = 20_000  # bootstrap resamples of the CIs
    policy_episodes: int = 5  # episodes for the policy figures' distances
    inference_rounds: int = 3  # rounds that time each actor for the inference figure
    paired: bool = True  # False: a LoRA method runs as one script run, not from its base run's checkpoint
    method_seeds: dict[str, list[int]] = field(default_factory=dict)  # a method's own seeds (else `seeds`)
    env_seeds: dict[str, list[int]] = field(default_factory=dict)  # an env's own seeds (else `seeds`)
    env_methods: dict[str, list[str]] = field(default_factory=dict)  # an env's own methods, those in `methods`
    switch: str | None = None  # "paper": LoRA methods without a switch of their own switch at the paper's step

    def methods_of(self, env: str) -> list[str]:
        return [m for m in self.env_methods.get(env, self.methods) if m in self.methods]

    def seeds_of(self, env: str, method: str) -> list[int]:
        return self.method_seeds.get(method, self.env_seeds.get(env, self.seeds))


GRIDS = {
    # Every method of the paper's main figure (SePS only where there are more than 2 agents). The
    # results page shows its run of 2026-12-14 with PS, PS+LoRA and NPS only, before phase 2 followed
    # the authors' code.
    "main": Grid(["2s3z", "3s5z", "halfcheetah2x3", "walker3x2"], ["ps", "ps+lora", "nps", "mtl", "seps", "seps+lora"],
                 [1, 2, 3, 4, 5],
                 {"2s3z": 200_000, "3s5z": 300_000, "walker3x2": 300_000, "halfcheetah2x3": 300_000}),
    "ranks": Grid(["2s3z"], ["ps", *RANKS.values()], [1, 2, 3], {"2s3z": 200_000}),
    "switch": Grid(["walker3x2", "2s3z"], ["ps", *SWITCHES.values()], [1, 2, 3],
                   {"walker3x2": 300_000, "2s3z": 200_000}),
    "layers": Grid(["halfcheetah2x3"], ["ps", *LAYERS.values()], [1, 2, 3],
                   {"halfcheetah2x3": 300_000}),
    # The phase-2 ablation from shared PS checkpoints at the scripts' 30% switch, 3 seeds. 2s3z is left
    # out: every phase-2 leg there reached a win rate of 1.00 within 20k steps of a 120k switch.
    "phase2": Grid(["halfcheetah2x3", "walker3x2"], ["ps", "lora-today", "lora-authors-init", "lora-full-std",
                   "lora-full-narrow", "lora-per-dim", "lora-authors"], [1, 2, 3],
                   {"halfcheetah2x3": 1_000_000, "walker3x2": 1_000_000}),
    "phase2-combat": Grid(["3s5z"], ["ps", "lora-today", "lora-authors-init", "lora-ps-lr", "lora-authors"],
                          [1, 2, 3], {"3s5z": 300_000}),
    # Beyond the paper: the phase-2 ablation's protocol and PS checkpoints, PS+LoRA and each option on top.
    "beyond": Grid(["halfcheetah2x3", "walker3x2", "3s5z"], ["ps", "lora-authors", *BEYOND_OPTIONS], [1, 2, 3],
                   {"halfcheetah2x3": 1_000_000, "walker3x2": 1_000_000, "3s5z": 300_000}),
    # The decisive experiment: a budget where PS has slowed down, the paper's switch rule and a fixed one.
    "decisive": Grid(["halfcheetah2x3", "3s5z"], ["ps", "ps+lora@0.3", "ps+lora@auto"], [1, 2, 3, 4, 5],
                     {"halfcheetah2x3": 3_000_000, "3s5z": 1_000_000}),
    # The paper's own settings at its budget (issue 37): MAPPO with `--preset paper`, 12M steps, switched
    # where the paper switches (walker3x2 at 2M, MMM2 at 7M), an eval every 200k (the preset's on
    # MaMuJoCo; 160k on SMAC maps). Cut as the issue says for a plan over 12 h on 2 workers
    # (docs/reproducing.md): no NPS, MMM2 on 3 seeds. `--methods ps ps+lora nps ps-pilot` adds NPS on 3
    # seeds and the 3M PS pilot on MMM2 (to see that PS learns it; the PS cells cover its 3M), `--seeds`
    # gives every env its seeds.
    "paper": Grid(["walker3x2", "MMM2"], ["ps", "ps+lora"], [1, 2, 3, 4, 5],
                  {"walker3x2": 12_000_000, "MMM2": 12_000_000}, flags=["--preset", "paper"], evals_per_run=60,
                  method_seeds={"nps": [1, 2, 3], "ps-pilot": [1]}, env_seeds={"MMM2": [1, 2, 3]},
                  env_methods={"walker3x2": ["ps", "ps+lora", "nps"], "MMM2": ["ps-pilot", "ps", "ps+lora"]},
                  # MMM2's first cells (2026-12-21 to 24, docs/benchmarks/paper-medivac200) ran with medivacs
                  # spawning at full energy; the env was fixed and they restart with the preset as it is.
                  switch="paper"),
    "smoke": Grid(["3m", "halfcheetah2x3"], ["ps", "ps+lora"], [1, 2], {"3m": 1200, "halfcheetah2x3": 1200},
                  flags=["--num-envs", "2", "--num-steps", "100", "--save-interval", "1"],
                  evals_per_run=2, eval_episodes=1, reps=2000, policy_episodes=1, inference_rounds=1),
    # The README's headline command as written (`--env walker3x2 --rank 8`, every other flag at its
    # default: 1M steps, an eval of 10 episodes every 50k), beside `--rank 0`, each run on its own.
    "headline": Grid(["walker3x2"], ["ps", "ps+lora"], [1, 2, 3], {"walker3x2": 1_000_000}, paired=False),
}


class GridCell(Cell):
    """A cell with the grid's eval schedule; `spec` rebuilds it in another process (Slurm)."""

    def __init__(self, runs_dir: Path, g: Grid, algo: str, env: str, method: str, seed: int) -> None:
        budget = g.budgets[env]
        methods = ALL_METHODS if g.paired else {name: replace(m, base=None) for name, m in ALL_METHODS.items()}
        if g.switch:
            methods = {name: replace(m, switch=g.switch) if m.base and m.switch is None else m
                       for name, m in methods.items()}
        super().__init__(runs_dir, algo, env, method, seed, budget, g.methods_of(env), methods,
                         eval_interval=max(budget // g.evals_per_run, 1))  # a pilot keeps the full runs' evals
        episodes = g.eval_episodes or EVAL_EPISODES[envs.is_mamujoco(env)]
        self.extra = ["--eval-interval", str(self.eval_interval), "--eval-episodes", str(episodes), *g.flags]
        self.runs_dir, self.grid = runs_dir, g

    def spec(self) -> dict:
        return {"runs_dir": str(self.runs_dir.resolve()), "grid": self.grid.__dict__, "cell": [self.algo, self.env,
                self.method, self.seed]}

    @classmethod
    def from_spec(cls, spec: dict) -> GridCell:
        return cls(Path(spec["runs_dir"]), Grid(**spec["grid"]), *spec["cell"])


def grid_cells(runs_dir: Path, g: Grid) -> list[GridCell]:
    n_agents = {env: len(envs.make_env(env).possible_agents) for env in g.envs}
    return [GridCell(runs_dir, g, a, e, m, s) for a in g.algos for e in g.envs for m in g.methods_of(e)
            for s in g.seeds_of(e, m)
            if not (m.startswith("seps") and n_agents[e] < 3)]  # SePS clusters need >= 3 agents


# ---- One cell: train, then write its results ------------------------------------------------------------
def family_of(env: str) -> str:
    """The env family, the top level of a marl-eval record."""
    return "mamujoco" if envs.is_mamujoco(env) else "combat"


def write_results(cell: GridCell) -> None:
    """`marl_eval.json` (marl-eval's layout) and `cell.json` (what the figures need besides) in the run folder."""
    curve = cell.curve()
    steps = {f"step_{i}": {"step_count": int(row["step"]), "return": [row["episodic_return"]],
                           **({"win_rate": [row["win_rate"]]} if "win_rate" in row else {})}
             for i, row in enumerate(curve)}
    key = "return" if metric(cell.env) == "episodic_return" else "win_rate"
    steps["absolute_metrics"] = {key: [score([row[metric(cell.env)] for row in curve])]}
    record = {family_of(cell.env): {cell.env: {f"{cell.algo}_{cell.method}": {f"seed_{cell.seed}": steps}}}}
    (cell.path / "marl_eval.json").write_text(json.dumps(record, indent=1))
    rows = []
    for path in sorted(cell.path.glob("progress*.csv")):
        with open(path) as f:
            rows += list(csv.DictReader(f))
    offset = cell.offset()
    entropy = [[float(r["time/total_timesteps"]) + offset, float(r["losses/entropy"])] for r in rows
               if r.get("eval/episodic_return") and r.get("losses/entropy")]  # at each eval
    sps = [float(r["charts/SPS"]) for r in rows if r.get("charts/SPS")]
    trainable = [float(r["params/actor_trainable"]) for r in rows if r.get("params/actor_trainable")]
    update_s = [float(r["time/update_s"]) for r in rows if r.get("time/update_s")]
    train_s = sum(float(r["time/rollout_s"]) for r in rows if r.get("time/rollout_s")) + sum(update_s)
    meta = {"algo": cell.algo, "env": cell.env, "method": cell.method, "seed": cell.seed, "budget": cell.budget,
            "eval_interval": cell.eval_interval, "metric": metric(cell.env), "switch_step": offset or None,
            "entropy": sorted(entropy),
            "n_agents": len(envs.make_env(cell.env).possible_agents),
            "actor_trainable": trainable[-1] if trainable else None,
            "median_sps": statistics.median(sps) if sps else None,
            "train_s": train_s,  # rollouts and updates of this cell (its base run's not counted), evals not
            "median_update_s": statistics.median(update_s) if update_s else None}  # per iteration
    (cell.path / "cell.json").write_text(json.dumps(meta, indent=1))


def published(folder: Path, cells: list[GridCell]) -> tuple[list, dict]:
    """The runs of a published grid folder (`--reuse`) that are cells of this grid with the same budget
    and eval interval, and the folder's whole marl-eval record."""
    import report  # benchmarks/report.py

    try:
        runs, _, _ = report.load_record(folder / report.RECORD)
        merged = json.loads((folder / "marl_eval.json").read_text())
    except (OSError, ValueError, KeyError) as err:
        sys.exit(f"error: --reuse {folder}: not a grid's results folder with runs.json and marl_eval.json ({err})")
    by_id = {identity(c): c for c in cells}
    return [r for r in runs if (cell := by_id.get(identity(r))) is not None
            and (r.meta["budget"], r.meta["eval_interval"]) == (cell.budget, cell.eval_interval)], merged


def reused_runs(held: tuple[list, dict], cells: list[GridCell]) -> tuple[list, dict]:
    """The cells a published grid folder holds (`held`, what `published` read) and their marl-eval
    record; a cell that has finished on disk here is not taken from it."""
    import report  # benchmarks/report.py

    runs, merged = held
    wanted = {identity(c): c for c in cells if c.final() is None}
    runs = [r for r in runs if identity(r) in wanted]
    # A paired LoRA cell that runs here needs its base run's switch checkpoint, so that base runs too.
    taken = {identity(r) for r in runs}
    key_of = {c.path: key for key, c in wanted.items()}
    bases = {key_of.get(c.base) for key, c in wanted.items() if key not in taken and c.base is not None}
    runs = [r for r in runs if identity(r) not in bases]
    record: dict = {}
    for r in runs:
        family, algo, seed = family_of(r.env), f"{r.algo}_{r.method}", f"seed_{r.seed}"
        report.merge_into(record, {family: {r.env: {algo: {seed: merged[family][r.env][algo][seed]}}}})
    return runs, record


# ---- A grid's unfinished cells, parked where they last (a new machine has no run folders) --------------
def _left_behind(name: str) -> bool:
    """The pickled envs (machine-bound, and not small) and tensorboard's events stay with the machine."""
    return name == ENVS_FILE or name.startswith("events.out.tfevents")


def _not_parked(folder: str, names: list[str]) -> list[str]:  # shutil.copytree's `ignore`
    return [name for name in names if _left_behind(name)]


def park(cells: list[GridCell], folder: Path, recorded: set = frozenset()) -> str:
    """Copy to `folder/<cell>` what each cell needs to resume, or to count as finished, elsewhere: its
    progress CSVs and metadata, its latest checkpoint and its kept switch checkpoints; not the pickled
    envs (a resumed cell starts new episodes), tensorboard's events or the cell's console log
    (`<cell>.log`, megabytes on a long run). A cell whose results the grid's published record holds
    (`recorded`, the identities `published` finds) needs none of this, unless an unfinished LoRA cell
    starts from its switch checkpoint: its copy in `folder`, parked while it ran, is removed."""
    unfinished = {c.path for c in cells if identity(c) not in recorded and c.final() is None}
    bases = {c.base for c in cells if c.path in unfinished and c.base is not None}
    parked, removed = [], []
    for cell in cells:
        latest = cell.path / "checkpoints" / "latest"
        if identity(cell) in recorded and cell.path not in bases:
            if (folder / cell.path.name).is_dir():
                shutil.rmtree(folder / cell.path.name)
                removed.append(cell.path.name)
            continue
        if not latest.exists():
            continue
        tmp = folder / f".{cell.path.name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "checkpoints").mkdir(parents=True)
        for path in cell.path.iterdir():
            if path.is_file() and not _left_behind(path.name):
                shutil.copy2(path, tmp / path.name)
            elif path.is_dir() and path.name != "checkpoints":  # kept switch checkpoints
                shutil.copytree(path, tmp / path.name, ignore=_not_parked)
        name = Path(latest.read_text().strip()).name  # a running cell writes its next checkpoint beside it
        shutil.copytree(cell.path / "checkpoints" / name, tmp / "checkpoints" / name, ignore=_not_parked)
        (tmp / "checkpoints" / "latest").write_text(latest.read_text())
        shutil.rmtree(folder / cell.path.name, ignore_errors=True)
        tmp.rename(folder / cell.path.name)
        parked.append(f"{cell.path.name} at step {grid.latest_step(cell.path)}")
    return (f"parked {len(parked)} cells in {folder}" + "".join(f"\n  {line}" for line in parked)
            + (f"\nremoved {len(removed)} parked cells the record holds" if removed else "")
            + "".join(f"\n  {name}" for name in removed))


def restore(cells: list[GridCell], folder: Path) -> str:
    """Copy each cell parked in `folder` into the runs folder, where the cell has no checkpoint yet."""
    restored = []
    for cell in cells:
        source = folder / cell.path.name
        if source.is_dir() and not (cell.path / "checkpoints" / "latest").exists():
            shutil.copytree(source, cell.path, dirs_exist_ok=True)
            restored.append(f"{cell.path.name} at step {grid.latest_step(cell.path)}")
    return f"restored {len(restored)} cells from {folder}" + "".join(f"\n  {line}" for line in restored)


def run_cell(cell: GridCell) -> bool:
    cell.runs_dir.mkdir(parents=True, exist_ok=True)
    log = cell.runs_dir / f"{cell.path.name}.log"
    ok = cell.final() is not None or grid.run_cell(cell, cell.runs_dir, cell.extra, log)
    if ok:
        write_results(cell)
    return ok


# ---- Launchers ------------------------------------------------------------------------------------------
class Launcher:
    """What `schedule` asks of a launcher; these defaults suit futures (local) and submitit's own watcher."""

    slots = sys.maxsize  # cells it runs at once; `schedule` hands it no more than that

    def submit(self, cells: list[GridCell]) -> list:
        raise NotImplementedError

    def refresh(self, jobs: list) -> None:
        """Called once per poll with the jobs still running, before `done` is asked of each."""

    def done(self, job) -> bool:
        return job.done()

    def succeeded(self, job) -> bool:
        try:
            return job.result() is not False
        except Exception:  # a leg's non-zero exit behind CommandFunction, or a failed job
            return False

    def describe(self, job) -> str:
        """What to print beside a failed cell."""
        return ""


class LocalLauncher(Launcher):
    def __init__(self, workers: int) -> None:
        self.pool = ThreadPoolExecutor(workers)
        self.slots = workers

    def submit(self, cells: list[GridCell]) -> list:
        return [self.pool.submit(run_cell, cell) for cell in cells]


class SlurmSilent(RuntimeError):
    """Slurm's accounting has not answered for longer than `--slurm-timeout`."""


# Slurm job states of a job that may still run (every other state is final).
SLURM_ACTIVE = {"PENDING", "RUNNING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED", "RESIZING", "SUSPENDED",
                "CONFIGURING", "COMPLETING", "SIGNALING", "STAGE_OUT", "STOPPED", "PREEMPTED"}
SUBMITIT_SIGNAL_S = 90  # submitit signals a job this long before its time limit, then requeues or stops it


class SubmititLauncher(Launcher):
    """Cells as Slurm job arrays through submitit; each job runs `reproduce.py --run-cell SPEC`.

    On a Slurm cluster the launcher reads the jobs' states itself, with one `sacct` and one `squeue`
    call per poll: submitit's watcher may wait up to 10 minutes between calls, and a job that dies
    without writing its result (SIGKILL, out of memory, `scancel`) is only known from Slurm's
    accounting. A job has ended when sacct says so twice in a row and squeue no longer lists it as
    active; every change of a job's state goes to `slurm_states.log` in the submitit folder. When
    either command does not answer for `silence_s`, `refresh` raises `SlurmSilent` rather than wait
    forever."""

    def __init__(self, folder: Path, cluster: str, partition: str | None, minutes: int, cpus: int,
                 silence_s: float = 600.0) -> None:
        import submitit

        self.submitit, self.cluster, self.silence_s = submitit, cluster, silence_s
        self.executor = submitit.AutoExecutor(folder=folder, cluster=cluster)
        params = dict(timeout_min=minutes, cpus_per_task=cpus, name="lorasa-repro")
        if partition:
            params["slurm_partition"] = partition
        self.executor.update_parameters(**params)
        self.states: dict[str, str] = {}  # job id ("12_3") -> Slurm state, from the last sacct call
        self.ended_in: dict[str, int] = {}  # job id -> consecutive sacct calls that showed it ended
        self.seen: dict[str, tuple] = {}  # job id -> (sacct state, squeue state) last written to state_log
        self.state_log = Path(folder) / "slurm_states.log"
        self.heard = time.monotonic()  # the last time sacct and squeue answered

    def submit(self, cells: list[GridCell]) -> list:
        with self.executor.batch():  # one job array
            jobs = [self.executor.submit(self.submitit.helpers.CommandFunction(
                [sys.executable, str(SCRIPT), "--run-cell", json.dumps(cell.spec())], verbose=False)) for cell in cells]
        return jobs

    def refresh(self, jobs: list) -> None:
        if self.cluster != "slurm" or not jobs:
            return
        arrays = sorted({job.job_id.split("_")[0] for job in jobs})
        commands = {"accounting (sacct)": ["sacct", "-n", "-P", "-X", "-o", "JobID,State", "-j", ",".join(arrays)],
                    "controller (squeue)": ["squeue", "-h", "-r", "-u", str(os.getuid()), "-o", "%i|%T"]}
        readings = {}
        for what, command in commands.items():
            try:
                readings[what] = subprocess.run(command, capture_output=True, text=True, timeout=30, check=True).stdout
            except (OSError, subprocess.SubprocessError) as err:
                silent = time.monotonic() - self.heard
                if silent > self.silence_s:
                    detail = getattr(err, "stderr", None) or err
                    raise SlurmSilent(f"Slurm's {what} has not answered for {silent:.0f} s "
                                      f"(last error: {str(detail).strip()})") from None
                return
        self.heard = time.monotonic()
        self.states.update(parse_sacct(readings["accounting (sacct)"]))
        queued = parse_sacct(readings["controller (squeue)"])  # the controller's own view of the jobs it holds
        for job in jobs:
            # sacct can show a task still pending as CANCELLED after another task of its array was
            # cancelled (their shared pending record, Slurm 22.05), so a job squeue lists as active
            # has not ended, whatever sacct says
            state, in_queue = self.states.get(job.job_id, "PENDING"), queued.get(job.job_id)
            ended = state not in SLURM_ACTIVE and in_queue not in SLURM_ACTIVE
            self.ended_in[job.job_id] = self.ended_in.get(job.job_id, 0) + 1 if ended else 0
            if self.seen.get(job.job_id) != (state, in_queue):  # a record of every change, to debug a grid
                self.seen[job.job_id] = (state, in_queue)
                self.state_log.parent.mkdir(parents=True, exist_ok=True)
                with open(self.state_log, "a") as log:
                    log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {job.job_id} sacct {state} "
                              f"squeue {in_queue or '-'}\n")

    def done(self, job) -> bool:
        if self.cluster != "slurm":
            return job.done()
        return job.paths.result_pickle.exists() or self.ended_in.get(job.job_id, 0) >= 2  # ended, twice in a row

    def succeeded(self, job) -> bool:
        if self.cluster == "slurm" and not job.paths.result_pickle.exists():
            return False  # it died before writing its result; asking submitit for it would wait
        return super().succeeded(job)

    def describe(self, job) -> str:
        state = self.states.get(job.job_id)
        return f"; Slurm job {job.job_id}{' ' + state if state else ''}, job log {job.paths.stderr}"


def parse_sacct(out: str) -> dict[str, str]:
    """`sacct -n -P -X -o JobID,State` lines -> {job id: state}; pending array ranges ("12_[3-5%2]")
    expand to their elements (a task's own row wins over its range's), and "CANCELLED by 0" reads as
    CANCELLED."""
    states = {}
    for line in out.splitlines():
        if "|" not in line:
            continue
        job_id, state = line.split("|")[:2]
        state = state.split()[0] if state.strip() else "UNKNOWN"
        if match := re.fullmatch(r"(\d+)_\[([\d,\-]+)(%\d+)?\]", job_id):
            for part in match.group(2).split(","):
                first, _, last = part.partition("-")
                for index in range(int(first), int(last or first) + 1):
                    states.setdefault(f"{match.group(1)}_{index}", state)
        else:
            states[job_id] = state
    return states


def schedule(cells: list[GridCell], launcher: Launcher, poll: float) -> list[GridCell]:
    """Run every unfinished cell, each once it can start (a paired LoRA cell once its base run has kept
    its switch checkpoint), with a progress bar over the grid. Returns the cells that failed.

    A local launcher gets a cell only when a worker is free, and ready LoRA cells go first, then the
    rest in grid order, so that an interrupted grid leaves complete pairs, env by env."""
    from tqdm import tqdm

    todo = [cell for cell in cells if cell.final() is None]
    for cell in cells:
        if cell.final() is not None and not (cell.path / "marl_eval.json").exists():
            write_results(cell)
    bar = tqdm(total=len(cells), initial=len(cells) - len(todo), unit="cell", desc="grid", dynamic_ncols=True)
    running: dict[Path, tuple[GridCell, object]] = {}
    failed: list[GridCell] = []
    while todo or running:
        ready = [cell for cell in todo if cell.base is None or cell.start() is not None]
        ready = sorted(ready, key=lambda cell: cell.base is None)[: max(launcher.slots - len(running), 0)]
        if ready:
            running.update({c.path: (c, job) for c, job in zip(ready, launcher.submit(ready), strict=True)})
            todo = [cell for cell in todo if cell not in ready]
        launcher.refresh([job for _, job in running.values()])
        for path, (cell, job) in list(running.items()):
            if launcher.done(job):
                del running[path]
                bar.update(1)
                if not launcher.succeeded(job):
                    failed.append(cell)
                    tqdm.write(f"FAILED {cell.path.name} (log: {cell.runs_dir / cell.path.name}.log"
                               f"{launcher.describe(job)})")
        waiting = {cell.path for cell in todo} | set(running)
        for cell in [c for c in todo if c.base is not None and c.base not in waiting and c.start() is None]:
            todo.remove(cell)  # its base run is done or failed without the checkpoint it needs
            failed.append(cell)
            bar.update(1)
            tqdm.write(f"FAILED {cell.path.name}: its base run kept no switch checkpoint")
        if todo or running:
            time.sleep(poll)
    bar.close()
    return failed


def check_slurm(partition: str | None, minutes: int) -> str | None:
    """Why `--launcher slurm` cannot run here, in one line, or None."""
    if shutil.which("sbatch") is None:
        return ("--launcher slurm: sbatch is not on PATH (run this on a Slurm login node; to try the path on "
                "one machine, start a local cluster with benchmarks/local_slurm.sh start)")
    if minutes * 60 < SUBMITIT_SIGNAL_S + 90:
        return (f"--time {minutes}: submitit signals a job {SUBMITIT_SIGNAL_S} s before its time limit and then "
                "stops it, so give at least 3 minutes per cell")
    if partition:
        listed = subprocess.run(["sinfo", "-h", "-o", "%R"], capture_output=True, text=True, timeout=30)
        names = sorted(set(listed.stdout.split()))
        if listed.returncode == 0 and partition not in names:
            return f"--partition {partition}: no such Slurm partition; this cluster has: {', '.join(names) or 'none'}"
    return None


def run_seconds(env: str, steps: float, eval_interval: int, episodes: int, legs: int = 1, cost: float = 1.0,
                sps: dict[str, float] = SPS) -> float:
    """Estimated worker-seconds of one training run: `steps` env steps at `sps` (times `cost`), its
    evals (`episodes` every `eval_interval` steps, at `EVAL_SPS`) and `legs` process start-ups."""
    eval_steps = steps / eval_interval * episodes * (1000 if envs.is_mamujoco(env) else 100)
    return steps * cost / sps.get(env, 1000) + eval_steps / EVAL_SPS[envs.is_mamujoco(env)] + legs * START_S


def plan(cells: list[GridCell], workers: int) -> str:
    """The cells and an estimated wall time from `SPS` (training, evals, process start-ups) of those
    not finished yet, less the steps a partly run cell has done (its latest checkpoint)."""
    seconds = 0.0
    todo = [cell for cell in cells if cell.final() is None]
    for cell in todo:
        steps = cell.budget - (cell.switch if cell.base is not None and cell.switch != "auto" else 0)
        if cell.base is not None and cell.switch == "auto":
            steps = cell.budget // 2  # auto switches between 10% and 70%; assume the middle
        steps = max(steps - grid.latest_step(cell.path), 0)  # a LoRA run counts its steps from the switch
        cost = 1.05 if "nps" in cell.method else 1.0
        if cell.algo == "a2po":  # its update is 1.9-2.7x MAPPO's on combat maps, 1.1x on MaMuJoCo
            cost *= 1.1 if envs.is_mamujoco(cell.env) else 2.0  # (docs/benchmarks.md)
        episodes = int(cell.extra[cell.extra.index("--eval-episodes") + 1])
        legs = 1 + len(cell.keeps) + (cell.budget // (2 * cell.eval_interval) if "auto" in cell.keeps else 0)
        sps = PRESET_SPS if "--preset" in cell.extra else SPS  # the paper's larger rollouts train faster per step
        seconds += run_seconds(cell.env, steps, cell.eval_interval, episodes, legs, cost, sps)
    hours = seconds / 3600
    return (f"{len(cells)} cells, {len(cells) - len(todo)} finished; the rest about {hours:.1f} worker-hours: "
            f"{hours / workers:.1f} h on {workers} worker{'s' if workers > 1 else ''}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", choices=list(GRIDS), help="a named grid (else --envs --methods ...)")
    parser.add_argument("--envs", nargs="+", help="env names of the scripts' --env (explicit grid)")
    parser.add_argument("--methods", nargs="+", choices=list(ALL_METHODS), help="methods (explicit grid)")
    parser.add_argument("--seeds", nargs="+", type=int, help="seeds (default: the grid's, else 1 2 3)")
    parser.add_argument("--total-timesteps", type=int, help="budget of every run (default: the grid's per-env budget)")
    parser.add_argument("--algos", nargs="+", choices=["mappo", "a2po"], help="default: mappo")
    parser.add_argument("--evals-per-run", type=int, help=f"evals per run (default: the grid's, else {EVALS_PER_RUN})")
    parser.add_argument("--eval-episodes", type=int, help="episodes per eval (default: 32 combat, 10 MaMuJoCo)")
    parser.add_argument("--extra-flags", default="", help="flags for every run (--extra-flags=--num-envs=16)")
    parser.add_argument("--runs-dir", type=Path, help="default: runs/reproduce/<grid>")
    parser.add_argument("--out", type=Path, help="figures, tables, claims and merged JSON "
                        "(default: docs/benchmarks/<grid>, which the docs pages include)")
    parser.add_argument("--launcher", choices=["local", "slurm"], default="local")
    parser.add_argument("--workers", type=int, default=2, help="local: cells at once, each on one torch thread")
    parser.add_argument("--partition", help="slurm: partition")
    parser.add_argument("--time", type=int, default=24 * 60, help="slurm: time limit per cell in minutes")
    parser.add_argument("--cpus", type=int, default=1, help="slurm: cpus per cell")
    parser.add_argument("--slurm-timeout", type=float, default=600.0,
                        help="slurm: stop waiting when Slurm's accounting (sacct) has not answered for this many s")
    parser.add_argument("--submitit-cluster", default="slurm", choices=["slurm", "local", "debug"],
                        help="submitit's executor for --launcher slurm (local/debug: test it without a cluster)")
    parser.add_argument("--poll", type=float, help="seconds between checks of cells (default: 1 local, 10 slurm)")
    parser.add_argument("--reps", type=int, help="bootstrap resamples of the CIs (default 20000; smoke 2000)")
    parser.add_argument("--reuse", type=Path, metavar="FOLDER",
                        help="a grid's published results (its runs.json and marl_eval.json, e.g. "
                        "docs/benchmarks/main): count the cells it has as finished, run the rest, and report both "
                        "(a grid split across machines or sessions, where only that folder travels)")
    parser.add_argument("--park", type=Path, metavar="FOLDER",
                        help="copy what each cell needs to resume or count as finished elsewhere (progress CSVs, "
                        "latest and switch checkpoints; not the pickled envs) to FOLDER/<cell>, and exit; safe while "
                        "the grid runs. With --reuse, the cells its record holds are left out and their old copies "
                        "removed")
    parser.add_argument("--restore", type=Path, metavar="FOLDER",
                        help="first copy the cells parked in FOLDER into the runs folder (where a cell has no "
                        "checkpoint yet), then run as usual: a grid that spans machines resumes its cells")
    parser.add_argument("--plan", action="store_true", help="print the cells and the estimated wall time, run nothing")
    parser.add_argument("--plots-only", action="store_true", help="aggregate, draw and print claims from disk only")
    parser.add_argument("--no-policy-figures", action="store_true", help="skip the figures of one trained checkpoint")
    parser.add_argument("--policy-episodes", type=int, help="episodes for the policy figures (default 5; smoke 1)")
    parser.add_argument("--run-cell", help=argparse.SUPPRESS)  # one cell, in a Slurm job
    opts = parser.parse_args()
    if opts.run_cell:
        sys.exit(0 if run_cell(GridCell.from_spec(json.loads(opts.run_cell))) else 1)

    name = opts.grid or "custom"
    if opts.grid:
        g = Grid(**GRIDS[opts.grid].__dict__)
    elif opts.envs and opts.methods:
        g = Grid(opts.envs, opts.methods, [1, 2, 3], {})
    else:
        parser.error("give --grid, or --envs and --methods")
    g.envs, g.methods = opts.envs or g.envs, opts.methods or g.methods
    g.seeds, g.algos = opts.seeds or g.seeds, opts.algos or g.algos
    if opts.seeds:  # every env and method gets those seeds
        g.method_seeds, g.env_seeds = {}, {}
    g.evals_per_run, g.eval_episodes = opts.evals_per_run or g.evals_per_run, opts.eval_episodes or g.eval_episodes
    g.flags = [*g.flags, *shlex.split(opts.extra_flags)]
    g.budgets = {env: opts.total_timesteps or g.budgets.get(env) or DEFAULT_BUDGET[envs.is_mamujoco(env)]
                 for env in g.envs}
    runs_dir = opts.runs_dir or Path("runs/reproduce") / name
    out = opts.out or grid.ROOT / "docs" / "benchmarks" / name
    try:
        cells = grid_cells(runs_dir, g)
    except ValueError as err:
        parser.error(str(err))
    held = published(opts.reuse, cells) if opts.reuse else ([], {})
    reused = reused_runs(held, cells) if opts.reuse else ([], {})
    done = {identity(r) for r in reused[0]}
    to_run = [c for c in cells if identity(c) not in done]
    if opts.reuse:
        print(f"{len(done)} cells reused from {opts.reuse}")
    if opts.park:
        print(park(cells, opts.park, {identity(r) for r in held[0]}))
        return
    if opts.restore:
        print(restore(cells, opts.restore))
    if opts.plan:
        print(plan(to_run, opts.workers))
        return
    failed = []
    if not opts.plots_only:
        if opts.launcher == "local":
            launcher = LocalLauncher(opts.workers)
            # A job a script starts in the background (`cmd &`) begins with SIGINT ignored; take it back,
            # so that `kill -INT -<process group>` stops the grid as Ctrl-C does. The signal must reach the
            # group: the grid does not pass it on, so its pid alone leaves the running cells training.
            signal.signal(signal.SIGINT, signal.default_int_handler)
        else:
            if opts.submitit_cluster == "slurm" and (problem := check_slurm(opts.partition, opts.time)):
                sys.exit(f"error: {problem}")
            launcher = SubmititLauncher(runs_dir / "submitit", opts.submitit_cluster, opts.partition, opts.time,
                                        opts.cpus, opts.slurm_timeout)
        # A local worker gets its next cell at the next check, so local checks are frequent.
        try:
            failed = schedule(to_run, launcher, opts.poll or (1.0 if opts.launcher == "local" else 10.0))
        except KeyboardInterrupt:
            grid.STOP.set()  # no cell starts another leg
            if opts.launcher != "local":
                sys.exit("\nCtrl-C: stopped waiting; the jobs already submitted keep running (squeue; scancel "
                         "them before running the same command again, which submits every unfinished cell)")
            print("\nCtrl-C: each running cell saves a checkpoint and stops (Ctrl-C again to quit at once); "
                  "the same command resumes the grid", file=sys.stderr, flush=True)
            try:
                launcher.pool.shutdown(wait=True)
            except KeyboardInterrupt:
                pass
            sys.exit(130)
        except SlurmSilent as err:
            sys.exit(f"error: {err}. Stopped waiting; the cells that finished are kept, and the same command "
                     "submits the rest (check the cluster with sinfo / squeue first)")
    import report  # benchmarks/report.py: matplotlib (the `repro` extra)

    report.report(cells, out, opts.reps or g.reps, ABLATIONS,
                  0 if opts.no_policy_figures else opts.policy_episodes or g.policy_episodes, g.inference_rounds,
                  reused)
    if failed:
        sys.exit(f"error: {len(failed)} cells failed: " + ", ".join(c.path.name for c in failed))


if __name__ == "__main__":
    main()
