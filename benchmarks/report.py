"""Aggregate a grid of benchmarks/reproduce.py (rliable's statistics), draw the figures, print the claims table.

Reads only the results on disk: `marl_eval.json` and `cell.json` in each run folder (and, for the
policy figures, one PS+LoRA checkpoint per env). Writes to the output folder:

    marl_eval.json        every cell merged, in marl-eval's layout
    runs.json             what the tables are computed from (each run's evals and cell.json, the
                          bootstrap resamples, the ablations), so that `--check` can recompute them
    aggregate.md          per env and method: seeds, IQM and mean of the score with 95% CIs, final eval
    claims.md             each paper claim, what we measured with its CI, and a verdict
    seeds.md              per env: each method's per-seed scores, IQM [95% CI] and P(method > PS)
    methods.md            per env: each method's IQM, P(> PS) and P(> NPS), trainable parameters, final
                          entropy and training hours (grids run since the cells record their training time)
    learning_curves.png   per env: IQM over seeds at each eval step with a 95% CI band, one line per method,
                          the switch dotted, other code's MAPPO levels as stars where the budget reaches them
    aggregate_scores.png  per env: IQM and mean of the score with 95% CIs
    params_vs_agents.png  trainable actor parameters against the number of agents (paper Fig. 3)
    training_sps.png      median training env steps per second of each method
    inference_ms.png      actor inference per env step (8 envs): PS, NPS, PS+LoRA with adapters, merged
    ablation_*.png        score against rank / switch point / adapted layers / phase-2 options, where the grid has them
    beyond.md             the options beyond the paper on top of PS+LoRA: scores, P(> PS+LoRA), P(> PS),
                          parameters, update time over PS+LoRA's (where run: the beyond grid)
    phase2.md             the phase-2 ablation: per-seed scores, IQM, P(row > PS), final entropy (where run)
    switch.md             the same for the switch points (where run: the switch and decisive grids)
    phase2_entropy.png    the policy entropy at each eval, PS against the phase-2 and switch rows (where run)
    policy_<env>.png      one PS+LoRA actor: Wasserstein distances between agents, sparsity, layer norms

`python benchmarks/report.py --check docs/benchmarks` recomputes the tables of every folder there that
has a runs.json and exits 1, naming each table that differs (CI runs it, so a table edited by hand or
left behind by a change of this module fails).

The score of a run is the mean of its last 4 evals (`score`). CIs are percentile
stratified-bootstrap intervals over seeds, as rliable computes them (`_interval`). A verdict compares two methods by the
probability of improvement P(X > Y) over their seeds, with its 95% CI:
  "X beats Y":          reproduced if the CI lies above 0.5, not reproduced if below, else inconclusive;
  "X is close to Y":    not reproduced if the CI lies below 0.5, reproduced if its lower end is at
                        least 0.3 (Y wins at most 70% of the seed pairs), else inconclusive.
A claim with fewer than 3 seeds of either method gets no verdict ("too few seeds").
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import trim_mean

CLOSE = 0.3  # "X is close to Y": the lower end of the CI of P(X > Y) is at least this
MIN_SEEDS = 3  # a verdict needs this many seeds of both methods (the bootstrap CI of 1 or 2 seeds is degenerate)
SCORE_EVALS = 4


def score(values: list[float]) -> float:
    """The score of a run: the mean of its last SCORE_EVALS evals (the last 20% of a 20-eval run)."""
    return float(np.mean(values[-SCORE_EVALS:]))


@dataclass
class Run:
    algo: str
    env: str
    method: str
    seed: int
    steps: np.ndarray
    values: np.ndarray
    meta: dict

    @property
    def score(self) -> float:
        return score(list(self.values))


def identity(x) -> tuple[str, str, str, int]:
    """(algo, env, method, seed) of a grid cell or a `Run`: what a run of a grid is."""
    return x.algo, x.env, x.method, x.seed


def load(cells) -> tuple[list[Run], dict]:
    """The finished cells' curves (the grid's metric) and their merged marl-eval record."""
    runs, merged = [], {}
    for cell in cells:
        path = cell.path / "marl_eval.json"
        if not path.exists():
            continue
        record = json.loads(path.read_text())
        meta = json.loads((cell.path / "cell.json").read_text())
        (family, tasks), = record.items()
        (_, algos), = tasks.items()
        (_, seeds), = algos.items()
        (_, steps), = seeds.items()
        key = "return" if meta["metric"] == "episodic_return" else "win_rate"
        rows = [v for k, v in steps.items() if k.startswith("step_")]
        runs.append(Run(cell.algo, cell.env, cell.method, cell.seed, np.array([r["step_count"] for r in rows]),
                        np.array([np.mean(r[key]) for r in rows]), meta))
        merge_into(merged, record)
    return runs, merged


def merge_into(merged: dict, record: dict) -> None:
    """Add a marl-eval record (family -> env -> algorithm -> seed -> steps) to `merged`."""
    for family, tasks in record.items():
        for env, by_algo in tasks.items():
            for algo, by_seed in by_algo.items():
                merged.setdefault(family, {}).setdefault(env, {}).setdefault(algo, {}).update(by_seed)


def _interval(score_dict: dict, stat, reps: int) -> dict[str, tuple]:
    """Point estimate and 95% percentile CI of `stat` for each entry of `score_dict`, by rliable's
    stratified bootstrap over seeds: every resample redraws the rows (seeds) of each array of an
    entry with replacement, independently per task and eval step. `stat` maps arrays with a leading
    axis of resamples to (resamples, k) values, so all `reps` resamples are computed at once (rliable
    calls its function once per resample: one P(X > Y) of 5 seeds with 20000 resamples took 39 s
    with rliable and 1.1 s here, on a busy 2-core machine). The indices are drawn as
    rliable's `get_interval_estimates` draws them, one `np.random.choice` per array and resample
    from numpy's global RNG, seeded with 0 here so that the tables do not depend on what ran
    before; the intervals equal rliable's (tests/test_reproduce.py)."""
    np.random.seed(0)
    alpha = (1.0 - 0.95) / 2  # the percentiles as arch's conf_int computes them, to the last bit
    out = {}
    for key, arrays in score_dict.items():
        arrays = list(arrays) if isinstance(arrays, list) else [arrays]
        draws = [[np.random.choice(len(a), a.shape) for a in arrays] for _ in range(reps)]
        resampled = [np.take_along_axis(a[None], np.stack([d[i] for d in draws]), axis=1)
                     for i, a in enumerate(arrays)]
        values = stat(*resampled)
        lower, upper = np.percentile(values, [100 * alpha, 100 * (1.0 - alpha)], axis=0)
        out[key] = (stat(*(a[None] for a in arrays))[0], lower, upper)
    return out


def _iqm(x: np.ndarray) -> np.ndarray:
    """rliable's IQM (the 25% trimmed mean over runs and tasks) of each resample x[i], shaped
    (resamples, runs, tasks) or (resamples, runs, tasks, eval steps): one IQM per eval step then."""
    return trim_mean(x.reshape(len(x), -1, *x.shape[3:]), 0.25, axis=1)


def _probability_of_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) of each resample pair (x[i], y[i]) of one task's scores: the share of seed pairs
    where X wins, a tie counting half (the Mann-Whitney U over n_x n_y, as rliable computes it)."""
    x, y = x.reshape(len(x), -1), y.reshape(len(y), -1)
    wins = (x[:, :, None] > y[:, None, :]).sum(axis=(1, 2)) + 0.5 * (x[:, :, None] == y[:, None, :]).sum(axis=(1, 2))
    return wins / (x.shape[1] * y.shape[1])


def scores(runs: list[Run]) -> dict[tuple[str, str], dict[str, np.ndarray]]:
    """{(algo, env): {method: scores over seeds}}."""
    out: dict = defaultdict(dict)
    for run in sorted(runs, key=lambda r: r.seed):
        out[run.algo, run.env].setdefault(run.method, [])
        out[run.algo, run.env][run.method].append(run.score)
    return {k: {m: np.array(v) for m, v in d.items()} for k, d in out.items()}


def aggregate(runs: list[Run], reps: int) -> dict[tuple[str, str], dict[str, dict]]:
    """IQM and mean with 95% CIs per (algo, env) and method."""
    out = {}
    for key, by_method in scores(runs).items():
        est = _interval({m: s[:, None] for m, s in by_method.items()},
                        lambda s: np.stack([_iqm(s), s.reshape(len(s), -1).mean(axis=1)], axis=1), reps)
        out[key] = {m: {"n": len(by_method[m]), "iqm": tuple(float(x[0]) for x in est[m]),
                        "mean": tuple(float(x[1]) for x in est[m])} for m in by_method}
    return out


def improvement(x: np.ndarray, y: np.ndarray, reps: int) -> tuple[float, float, float]:
    """P(X > Y) over the seeds of two methods, with its 95% CI."""
    (est,) = _interval({"x,y": [x[:, None], y[:, None]]},
                       lambda a, b: _probability_of_improvement(a, b)[:, None], reps).values()
    return tuple(float(v[0]) for v in est)


def curves(runs: list[Run], reps: int) -> dict[tuple[str, str], dict[str, tuple]]:
    """{(algo, env): {method: (steps, IQM, lower, upper)}} at the eval steps all seeds have."""
    grouped: dict = defaultdict(lambda: defaultdict(list))
    for run in runs:
        grouped[run.algo, run.env][run.method].append(run)
    out: dict = defaultdict(dict)
    for key, by_method in grouped.items():
        for method, group in by_method.items():
            interval = group[0].meta["eval_interval"]
            aligned = []  # eval steps land within one iteration of a multiple of the interval
            for r in group:
                grid_steps = np.round(r.steps / interval).astype(int) * interval
                order = np.argsort(-np.abs(r.steps - grid_steps), kind="stable")  # the closest eval wins a tie
                aligned.append({grid_steps[i]: r.values[i] for i in order})
            steps = sorted(set.intersection(*(set(a) for a in aligned)))
            table = np.array([[a[s] for s in steps] for a in aligned])[:, None, :]
            (est,) = _interval({method: table}, _iqm, max(reps // 20, 200)).values()
            out[key][method] = (np.array(steps), *est)
    return out


# ---- Claims ------------------------------------------------------------------------------------------
def beats(p: tuple[float, float, float]) -> str:
    return "reproduced" if p[1] > 0.5 else "not reproduced" if p[2] < 0.5 else "inconclusive"


def close(p: tuple[float, float, float]) -> str:
    return "not reproduced" if p[2] < 0.5 else "reproduced" if p[1] >= CLOSE else "inconclusive"


def combine(verdicts: list[str]) -> str:
    if "not reproduced" in verdicts:
        return "not reproduced"
    return "reproduced" if verdicts and all(v == "reproduced" for v in verdicts) else "inconclusive"


def fmt(x: tuple[float, float, float], digits: int = 2) -> str:
    return f"{x[0]:.{digits}f} [{x[1]:.{digits}f}, {x[2]:.{digits}f}]"


def claims(runs: list[Run], agg: dict, reps: int, ablations: dict[str, dict]) -> str:
    """The claims table; `ablations` names the methods of the rank, switch and layer grids
    (`{"ranks": {rank: method}, "switch": {fraction or "auto": method}, "layers": {label: method}}`)."""
    by_key = scores(runs)
    params = {(r.env, r.method): r.meta["actor_trainable"] for r in runs}
    lines = ["| claim | algo / env | measured (P(X > Y) with 95% CI over seeds) | verdict |", "|---|---|---|---|"]

    def compare(claim: str, key: tuple, pairs: list[tuple[str, str]], rule, note: str = "") -> None:
        have = by_key.get(key, {})
        if not all(x in have and y in have for x, y in pairs):
            return
        probs = [improvement(have[x], have[y], reps) for x, y in pairs]
        measured = "; ".join(f"P({x} > {y}) = {fmt(p)}" for (x, y), p in zip(pairs, probs, strict=True))
        seeds = min(len(have[m]) for pair in pairs for m in pair)
        verdict = combine([rule(p) for p in probs]) if seeds >= MIN_SEEDS else f"too few seeds ({seeds})"
        lines.append(f"| {claim} | {key[0]} / {key[1]} | {measured}{note} | {verdict} |")

    for key in sorted(by_key):
        env = key[1]
        compare("PS+LoRA beats PS", key, [("ps+lora", "ps")], beats)
        if params.get((env, "ps+lora")) and params.get((env, "nps")):
            ratio = params[env, "ps+lora"] / params[env, "nps"]
            note = f"; trainable actor parameters {ratio:.2f}x NPS's"
            compare("PS+LoRA is close to NPS with fewer parameters", key, [("ps+lora", "nps")],
                    (lambda p, r=ratio: close(p) if r < 1 else "not reproduced"), note)
        compare("PS+LoRA is close to MTL", key, [("ps+lora", "mtl")], close)
        compare("SePS+LoRA beats SePS", key, [("seps+lora", "seps")], beats)
        ranks = [m for r, m in ablations["ranks"].items() if r != 8]
        compare("r = 8 is a good default (close to every other rank)", key, [("ps+lora", m) for m in ranks], close)
        switches = ablations["switch"]
        compare("an early switch hurts (auto beats 10%)", key, [(switches["auto"], switches[0.1])], beats)
        compare("a competent switch helps (PS+LoRA at auto beats PS)", key, [(switches["auto"], "ps")], beats)
        fixed = [m for s, m in switches.items() if s != "auto" and m in by_key[key]]
        if fixed and switches["auto"] in by_key[key]:
            best = max(fixed, key=lambda m: agg[key][m]["iqm"][0])
            compare(f"auto is as good as the best fixed switch ({best})", key, [(switches["auto"], best)], close)
        others = [m for m in ablations["layers"].values() if m != "ps+lora"]
        compare("all-layer placement is best", key, [("ps+lora", m) for m in others], beats)
        for label, method in ablations.get("beyond", {}).items():
            if method != "lora-authors":
                compare(f"{label} beats PS+LoRA (this package's question, not the paper's)", key,
                        [(method, "lora-authors")], beats)
    if len(lines) == 2:
        lines.append("| (no claim has both of its methods in these results) | | | |")
    return "\n".join(lines)


def rows_table(runs: list[Run], agg: dict, reps: int, rows: dict[str, str], header: str = "phase 2",
               ps_label: str = "PS continued") -> str:
    """Rows against PS (the phase-2 ablation, the switch points, every method): per env, PS (`ps_label`)
    and each row (`{label: method}`) with its per-seed scores, IQM [95% CI], P(row > PS) and the policy
    entropy at the last eval (mean over seeds)."""
    by_key = scores(runs)
    entropy: dict = defaultdict(list)
    for run in runs:
        if run.meta.get("entropy"):
            entropy[run.algo, run.env, run.method].append(run.meta["entropy"][-1][1])
    lines = [f"| algo / env | {header} | seeds' scores | IQM score [95% CI] | P(row > PS) [95% CI] | final entropy |",
             "|---|---|---|---|---|---:|"]
    for key, by_method in sorted(by_key.items()):
        present = [(label, m) for label, m in rows.items() if m in by_method]
        if not present or "ps" not in by_method:
            continue
        digits = 2 if max(abs(agg[key][m]["iqm"][0]) for m in by_method) < 10 else 0
        for label, method in [(ps_label, "ps"), *present]:
            seeds = ", ".join(f"{v:.{digits}f}" for v in by_method[method])
            p = "" if method == "ps" else fmt(improvement(by_method[method], by_method["ps"], reps))
            ent = entropy.get((*key, method))
            ent_text = f"{np.mean(ent):.2f}" if ent else ""
            lines.append(f"| {key[0]} / {key[1]} | {label} | {seeds} | {fmt(agg[key][method]['iqm'], digits)} | "
                         f"{p} | {ent_text} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def methods_table(runs: list[Run], agg: dict, reps: int) -> str:
    """Per env, every method: seeds, IQM [95% CI], P(method > PS) and P(method > NPS) with CIs, trainable
    actor parameters, the policy entropy at the last eval and the hours its cells spent training
    (rollouts and updates, summed over seeds; a paired LoRA cell's base run counts under PS). Empty
    unless the cells recorded their training time (`train_s`)."""
    if not any("train_s" in r.meta for r in runs):
        return ""
    by_key = scores(runs)
    lines = ["| algo / env | method | seeds | IQM score [95% CI] | P(method > PS) | P(method > NPS) | "
             "trainable actor params | final entropy | training h |", "|---|---|---:|---|---|---|---:|---:|---:|"]
    for key, by_method in sorted(by_key.items()):
        digits = 2 if max(abs(agg[key][m]["iqm"][0]) for m in by_method) < 10 else 0
        for method, values in by_method.items():
            group = [r for r in runs if (r.algo, r.env, r.method) == (*key, method)]
            vs = [fmt(improvement(values, by_method[base], reps)) if base in by_method and base != method else ""
                  for base in ("ps", "nps")]
            params = {r.meta.get("actor_trainable") for r in group} - {None}
            entropy = [r.meta["entropy"][-1][1] for r in group if r.meta.get("entropy")]
            timed = [r.meta.get("train_s") for r in group]  # cells from before it was recorded have none
            hours = f"{sum(timed) / 3600:.1f}" if all(timed) else ""
            lines.append(f"| {key[0]} / {key[1]} | {method} | {len(values)} | {fmt(agg[key][method]['iqm'], digits)} | "
                         f"{vs[0]} | {vs[1]} | {', '.join(f'{p:,.0f}' for p in sorted(params))} | "
                         f"{f'{np.mean(entropy):.2f}' if entropy else ''} | {hours} |")
    return "\n".join(lines)


def median_meta(runs: list[Run], row: tuple[str, str, str], field: str) -> float | None:
    """The median of a `cell.json` field over the seeds of one (algo, env, method), or None."""
    values = [r.meta[field] for r in runs if (r.algo, r.env, r.method) == row and r.meta.get(field)]
    return float(np.median(values)) if values else None


def beyond_table(runs: list[Run], agg: dict, reps: int, rows: dict[str, str], lora: str = "lora-authors") -> str:
    """The options beyond the paper (`{label: method}`; PS+LoRA's own row may be among them), each on top
    of PS+LoRA (`lora`): per env, PS, PS+LoRA and each option with its per-seed scores, IQM [95% CI],
    P(option > PS+LoRA) and P(option > PS) with CIs, trainable actor parameters, and the median update
    time per iteration over PS+LoRA's."""
    by_key = scores(runs)
    lines = ["| algo / env | row | seeds' scores | IQM score [95% CI] | P(row > PS+LoRA) | P(row > PS) | "
             "trainable actor params | update time / PS+LoRA's |", "|---|---|---|---|---|---|---:|---:|"]
    for key, by_method in sorted(by_key.items()):
        present = [(label, m) for label, m in rows.items() if m in by_method and m != lora]
        if not present or lora not in by_method or "ps" not in by_method:
            continue
        digits = 2 if max(abs(agg[key][m]["iqm"][0]) for m in by_method) < 10 else 0
        base_update = median_meta(runs, (*key, lora), "median_update_s")
        for label, method in [("PS continued", "ps"), ("PS+LoRA", lora), *present]:
            seeds = ", ".join(f"{v:.{digits}f}" for v in by_method[method])
            vs = [fmt(improvement(by_method[method], by_method[b], reps)) if method not in (b, "ps") else ""
                  for b in (lora, "ps")]
            params = median_meta(runs, (*key, method), "actor_trainable")
            update = median_meta(runs, (*key, method), "median_update_s")
            ratio = f"{update / base_update:.2f}x" if update and base_update and method != "ps" else ""
            lines.append(f"| {key[0]} / {key[1]} | {label} | {seeds} | {fmt(agg[key][method]['iqm'], digits)} | "
                         f"{vs[0]} | {vs[1]} | {f'{params:,.0f}' if params else ''} | {ratio} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def plot_entropy(runs: list[Run], methods: list[str], path: Path) -> Path | None:
    """The policy entropy (`losses/entropy`) at each eval, mean over seeds, per env: PS (black) and
    phase-2 rows, a row in one colour in every panel."""
    keys = sorted({(r.algo, r.env) for r in runs if r.method in methods and r.meta.get("entropy")})
    if not keys:
        return None
    colour = _colours(m for m in methods if m != "ps")
    plt = _pyplot()
    fig, axes = _panels(plt, len(keys))
    for ax, key in zip(axes, keys, strict=True):
        for method in ["ps", *methods]:
            group = [np.array(r.meta["entropy"]) for r in runs if (r.algo, r.env) == key and r.method == method
                     and r.meta.get("entropy")]
            if group:
                n = min(len(g) for g in group)
                steps = group[0][-n:, 0]
                ax.plot(steps, np.mean([g[-n:, 1] for g in group], 0), label=method,
                        **({"color": "black", "lw": 2} if method == "ps" else {"color": colour[method]}))
        ax.set(title=f"{key[1]} ({key[0]})", xlabel="env steps", ylabel="policy entropy (mean over seeds)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, path)


def aggregate_table(runs: list[Run], agg: dict) -> str:
    finals: dict = defaultdict(list)
    for run in runs:
        finals[run.algo, run.env, run.method].append(run.values[-1])
    lines = ["| algo | env | method | seeds | IQM score [95% CI] | mean score [95% CI] | final eval (mean) |",
             "|---|---|---|---:|---|---|---:|"]
    for (algo, env), by_method in sorted(agg.items()):
        digits = 2 if max(abs(v["iqm"][0]) for v in by_method.values()) < 10 else 0
        for method, v in by_method.items():
            final = float(np.mean(finals[algo, env, method]))
            lines.append(f"| {algo} | {env} | {method} | {v['n']} | {fmt(v['iqm'], digits)} | "
                         f"{fmt(v['mean'], digits)} | {final:.{digits}f} |")
    return "\n".join(lines)


def make_tables(runs: list[Run], reps: int, ablations: dict[str, dict]) -> tuple[dict, dict[str, str]]:
    """The aggregate and the markdown tables of a grid: {file name: text}."""
    agg = aggregate(runs, reps)
    tables = {"aggregate.md": aggregate_table(runs, agg), "claims.md": claims(runs, agg, reps, ablations)}
    methods = {m: m for m in dict.fromkeys(r.method for r in runs) if m != "ps"}
    if seeds := rows_table(runs, agg, reps, methods, header="method", ps_label="ps"):
        tables["seeds.md"] = seeds
    if rows := methods_table(runs, agg, reps):
        tables["methods.md"] = rows
    if beyond := beyond_table(runs, agg, reps, ablations.get("beyond", {})):
        tables["beyond.md"] = beyond
    if phase2 := rows_table(runs, agg, reps, ablations["phase2"]):
        tables["phase2.md"] = phase2
    switches = {f"PS+LoRA, switch at {s}": m for s, m in ablations["switch"].items()}
    if switch := rows_table(runs, agg, reps, switches, header="switch"):
        tables["switch.md"] = switch
    return agg, tables


# ---- The record the tables come from, and the check that they are fresh ----------------------------------
RECORD = "runs.json"


def save_record(path: Path, runs: list[Run], reps: int, ablations: dict[str, dict]) -> None:
    """Everything `make_tables` reads, as JSON (ablation keys such as 0.1 or 8 kept as pairs)."""
    record = {"reps": reps,
              "ablations": {name: [[k, v] for k, v in methods.items()] for name, methods in ablations.items()},
              "runs": [{"algo": r.algo, "env": r.env, "method": r.method, "seed": r.seed, "steps": r.steps.tolist(),
                        "values": r.values.tolist(), "meta": r.meta} for r in runs]}
    path.write_text(json.dumps(record) + "\n")


def load_record(path: Path) -> tuple[list[Run], int, dict[str, dict]]:
    record = json.loads(path.read_text())
    runs = [Run(r["algo"], r["env"], r["method"], r["seed"], np.array(r["steps"]), np.array(r["values"]), r["meta"])
            for r in record["runs"]]
    ablations = {name: {k: v for k, v in pairs} for name, pairs in record["ablations"].items()}
    return runs, record["reps"], ablations


def stale_tables(root: Path) -> list[str]:
    """One line for each table under `root/<grid>/` that differs from what its runs.json gives now."""
    problems = []
    for path in sorted(root.glob(f"*/{RECORD}")):
        _, tables = make_tables(*load_record(path))
        for name, text in tables.items():
            table = path.parent / name
            if not table.exists() or table.read_text() != text + "\n":
                problems.append(f"{table} is stale: regenerate it with python benchmarks/reproduce.py "
                                f"--grid {path.parent.name} --plots-only (or python benchmarks/report.py "
                                f"--tables {path.parent})")
    return problems


def write_tables(folder: Path) -> None:
    """Rewrite the tables of `folder` from its runs.json (no figures, no timing)."""
    _, tables = make_tables(*load_record(folder / RECORD))
    for name, text in tables.items():
        (folder / name).write_text(text + "\n")


# ---- Figures -----------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _panels(plt, n: int, width: float = 4.5, height: float = 3.4):
    fig, axes = plt.subplots(1, n, figsize=(width * n, height), squeeze=False)
    return fig, axes[0]


def _colours(methods) -> dict[str, str]:
    """One colour per method, in the order they first come, so that a method keeps it in every panel."""
    return {m: f"C{i % 10}" for i, m in enumerate(dict.fromkeys(methods))}


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


# Levels that other code reaches with MAPPO and its own settings (../shared/REFERENCE.md sections 6-7),
# drawn beside a grid's curves where its budget reaches them: a level to expect, not the same experiment.
REFERENCE_POINTS = {
    "walker3x2": ("HARL's MAPPO on Walker 2x3, its tuned config", [(1e6, 1650), (5e6, 3600), (10e6, 5000)]),
    "MMM2": ("MAPPO on SC2's MMM2 (Yu et al. 2022)", [(10e6, 0.90)]),
}


def plot_curves(runs: list[Run], reps: int, path: Path) -> Path:
    """IQM curves per env with 95% CI bands; a dotted line at each method's switch step, and the
    `REFERENCE_POINTS` that fall within the steps of the panel. A method has one colour in every panel."""
    plt = _pyplot()
    curve = curves(runs, reps)
    colour = _colours(r.method for r in runs)
    fig, axes = _panels(plt, len(curve))
    for ax, ((algo, env), by_method) in zip(axes, sorted(curve.items()), strict=True):
        last = max(steps[-1] for steps, *_ in by_method.values())
        for method, (steps, iqm, lo, hi) in by_method.items():
            (line,) = ax.plot(steps / 1e3, iqm, label=method, color=colour[method])
            ax.fill_between(steps / 1e3, lo, hi, color=line.get_color(), alpha=0.2)
            switch = {r.meta.get("switch_step") for r in runs if (r.algo, r.env, r.method) == (algo, env, method)}
            if len(switch) == 1 and (step := switch.pop()):
                ax.axvline(step / 1e3, color=line.get_color(), ls=":", lw=1)
        label, points = REFERENCE_POINTS.get(env, ("", []))
        if points := [(x, y) for x, y in points if x <= last * 1.05]:
            ax.plot([x / 1e3 for x, _ in points], [y for _, y in points], "k*", ms=9, label=label,
                    zorder=6)  # above the legend (zorder 5), which may sit over a point
        metric = runs[[r.env for r in runs].index(env)].meta["metric"].replace("_", " ")
        ax.set(title=f"{env} ({algo})", xlabel="env steps (k)", ylabel=f"greedy eval {metric} (IQM, 95% CI)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_scores(agg: dict, path: Path) -> Path:
    plt = _pyplot()
    fig, axes = _panels(plt, len(agg))
    for ax, ((algo, env), by_method) in zip(axes, sorted(agg.items()), strict=True):
        names = list(by_method)
        for offset, stat, marker in ((-0.15, "iqm", "o"), (0.15, "mean", "s")):
            pts = np.array([by_method[m][stat] for m in names])
            ax.errorbar(pts[:, 0], np.arange(len(names)) + offset, xerr=[pts[:, 0] - pts[:, 1], pts[:, 2] - pts[:, 0]],
                        fmt=marker, capsize=3, label=stat.upper() if stat == "iqm" else stat)
        ax.set_yticks(range(len(names)), names)
        ax.set(title=f"{env} ({algo})", xlabel="score: mean of the last 4 evals (95% CI)")
        ax.grid(alpha=0.3, axis="x")
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_params(path: Path) -> Path:
    """Trainable actor parameters against the number of agents, rank 8 (a SMAC-sized agent, as in
    benchmarks/train_speed.py), from sb3_lorasa.analysis.actor_sizes."""
    import torch

    from sb3_lorasa.analysis import actor_sizes
    from sb3_lorasa.vec_envs import EnvSpec

    # the actors' orthogonal inits: 5.8 s on one thread, 89 s on two beside a busy worker (load 4)
    torch.set_num_threads(1)
    plt = _pyplot()
    counts = [2, 4, 8, 16, 32]
    sizes = [actor_sizes(EnvSpec(n, 64, 128, True, 16), 8, [i % 2 for i in range(n)]) for n in counts]
    fig, (ax,) = _panels(plt, 1, 5.5, 3.8)
    for method in ("PS", "NPS", "MTL", "SePS", "PS+LoRA"):
        ax.plot(counts, [s[method][1] for s in sizes], marker="o", label=method)
    ax.set(xscale="log", yscale="log", xlabel="agents", ylabel="trainable actor parameters",
           title="obs 64, 16 actions, rank 8 (PS+LoRA: phase 2)")
    ax.set_xticks(counts, [str(c) for c in counts])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _bars(path: Path, groups: list[str], series: dict[str, list[float]], ylabel: str, title: str,
          width_in: float) -> Path:
    """One panel of grouped bars: a group per name of `groups`, a bar per series in each."""
    plt = _pyplot()
    fig, (ax,) = _panels(plt, 1, width_in, 3.6)
    width = 0.8 / max(len(series), 1)
    for i, (name, values) in enumerate(series.items()):
        ax.bar(np.arange(len(groups)) + i * width, values, width, label=name)
    ax.set_xticks(np.arange(len(groups)) + 0.4 - width / 2, groups)
    ax.set(ylabel=ylabel, title=title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_sps(runs: list[Run], path: Path) -> Path:
    sps: dict = defaultdict(list)
    for run in runs:
        if run.meta.get("median_sps"):
            sps[run.env, run.method].append(run.meta["median_sps"])
    env_names = sorted({e for e, _ in sps})
    methods = sorted({m for _, m in sps})
    series = {m: [np.mean(sps.get((e, m), [0])) for e in env_names] for m in methods}
    return _bars(path, env_names, series, "training env steps / s (median, one thread)", "training speed per method",
                 max(5.0, 1.2 * len(env_names) * len(methods) / 2))


INFERENCE_ACTORS = ("PS", "NPS", "PS+LoRA (adapters)", "PS+LoRA (merged)")


def inference_times(env: str, rounds: int = 3) -> dict[str, float]:
    """ms per actor call on one env step of 8 envs without autograd, fresh actors (rank 8), the
    median over `rounds` that time the actors one after another (benchmarks/train_speed.py's timer)."""
    import torch
    from train_speed import inference_ms  # benchmarks/train_speed.py

    from sb3_lorasa.lora import add_lora, merge_lora
    from sb3_lorasa.networks import RecurrentActor
    from sb3_lorasa.vec_envs import EnvSpec, make_array_env

    spec = EnvSpec.of(make_array_env(env))
    torch.set_num_threads(1)  # as the training scripts run; two threads beside busy workers crawl
    torch.manual_seed(0)

    def actor(sharing: str = "ps") -> RecurrentActor:
        return RecurrentActor(spec.obs_dim, spec.n_agents, spec.action_dim, spec.discrete, sharing=sharing)

    actors = dict(zip(INFERENCE_ACTORS, (actor(), actor("nps"), add_lora(actor(), 8), merge_lora(add_lora(actor(), 8))),
                      strict=True))
    times = [{name: inference_ms(a, 8, 5) for name, a in actors.items()} for _ in range(rounds)]
    return {name: float(np.median([t[name] for t in times])) for name in actors}


def plot_inference(env_names: list[str], path: Path, rounds: int = 3) -> tuple[Path, str]:
    """Actor inference time per env step of each method, as a figure and a markdown table."""
    times = {env: inference_times(env, rounds) for env in env_names}
    table = "| env | " + " | ".join(f"{name} (ms)" for name in INFERENCE_ACTORS) + " | merged / PS |\n"
    table += "|---|" + "---:|" * (len(INFERENCE_ACTORS) + 1) + "\n"
    for env, t in times.items():
        table += f"| {env} | " + " | ".join(f"{t[n]:.3f}" for n in INFERENCE_ACTORS)
        table += f" | {t['PS+LoRA (merged)'] / t['PS']:.2f}x |\n"
    series = {name: [times[e][name] for e in env_names] for name in INFERENCE_ACTORS}
    figure = _bars(path, env_names, series, "ms per actor call (8 envs, one thread)", "inference time per env step",
                   max(5.0, 1.5 * len(env_names)))
    return figure, table.rstrip("\n")


ABLATION_LABELS = ("adapter rank r", "switch (fraction of the budget)", "adapted layers", "phase-2 parameterisation",
                   "option beyond the paper")


def plot_ablation(agg: dict, xs: list, names: list[str], label: str, path: Path, log_x: bool = False) -> Path | None:
    """IQM score with its CI against an ablated setting, one panel per env that has it; PS as a band."""
    keys = [k for k, by_method in sorted(agg.items()) if sum(n in by_method for n in names) >= 2]
    if not keys:
        return None
    plt = _pyplot()
    fig, axes = _panels(plt, len(keys))
    for ax, key in zip(axes, keys, strict=True):
        by_method = agg[key]
        have = [(x, n) for x, n in zip(xs, names, strict=True) if n in by_method]
        pts = np.array([by_method[n]["iqm"] for _, n in have])
        numeric = all(isinstance(x, (int, float)) for x, _ in have)
        pos = [x for x, _ in have] if numeric else list(range(len(have)))
        ax.errorbar(pos, pts[:, 0], yerr=[pts[:, 0] - pts[:, 1], pts[:, 2] - pts[:, 0]], fmt="o-" if numeric else "o",
                    capsize=3, label="PS+LoRA")
        if "ps" in by_method:
            ps = by_method["ps"]["iqm"]
            ax.axhline(ps[0], color="grey", label="PS")
            ax.axhspan(ps[1], ps[2], color="grey", alpha=0.15)
        if log_x:
            ax.set_xscale("log", base=2)
        ax.set_xticks(pos, [str(x) for x, _ in have], **({} if numeric else {"rotation": 30, "ha": "right"}))
        ax.set(title=f"{key[1]} ({key[0]})", xlabel=label, ylabel="IQM score (95% CI)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_policy(checkpoint: Path, env: str, path: Path, episodes: int = 3) -> Path:
    """Wasserstein distances between agents, sparsity of shared weights and deltas, per-layer norms."""
    import torch

    from sb3_lorasa.analysis import action_distances, layer_norms, load_actor, sparsity_comparison

    torch.set_num_threads(1)
    plt = _pyplot()
    actor, _ = load_actor(checkpoint)
    fig, (ax_w, ax_s, ax_n) = _panels(plt, 3)
    dist = action_distances(actor, env, episodes=episodes, max_steps=2000)
    image = ax_w.imshow(dist, cmap="viridis")
    fig.colorbar(image, ax=ax_w)
    ax_w.set(title=f"{env}: Wasserstein distance between agents", xlabel="agent", ylabel="agent")
    for name, (thresholds, percent) in sparsity_comparison(actor).items():
        ax_s.plot(np.linspace(0, 1, len(thresholds)), percent, label=name)
    ax_s.set(title="% of |weights| >= threshold", xlabel="threshold (fraction of min..max)", ylabel="%")
    ax_s.legend(fontsize=8)
    norms = layer_norms(actor)
    layers = list(norms)
    for i, part in enumerate(("shared", "merged", "delta")):
        ax_n.bar(np.arange(len(layers)) + (i - 1) * 0.27, [norms[n][part] for n in layers], 0.27, label=part)
    ax_n.set_xticks(range(len(layers)), layers, rotation=45, ha="right", fontsize=7)
    ax_n.set(title="Frobenius norm per layer (mean over agents)")
    ax_n.legend(fontsize=8)
    return _save(fig, path)


def report(cells, out: Path, reps: int, ablations: dict[str, dict], policy_episodes: int = 5,
           inference_rounds: int = 3, reused: tuple[list[Run], dict] = ([], {})) -> None:
    """Aggregate the finished cells of a grid into `out` and print the tables (`ablations`: see `claims`);
    `policy_episodes` 0 skips the policy figures; `inference_rounds` rounds time each actor; `reused`:
    runs and their marl-eval record taken from an earlier record (`reproduce.py --reuse`)."""
    runs, merged = load(cells)
    order = {identity(c): i for i, c in enumerate(cells)}  # the grid's order, for the tables
    runs = sorted(runs + reused[0], key=lambda r: order[identity(r)])
    merge_into(merged, reused[1])
    if not runs:
        print("no finished cells yet")
        return
    out.mkdir(parents=True, exist_ok=True)
    (out / "marl_eval.json").write_text(json.dumps(merged, indent=1))
    save_record(out / RECORD, runs, reps, ablations)
    agg, tables = make_tables(runs, reps, ablations)
    for name, text in tables.items():
        (out / name).write_text(text + "\n")
        print(f"\n{text}")
    written = [plot_curves(runs, reps, out / "learning_curves.png"), plot_scores(agg, out / "aggregate_scores.png"),
               plot_params(out / "params_vs_agents.png"), plot_sps(runs, out / "training_sps.png"),
               *(plot_ablation(agg, list(methods), list(methods.values()), label, out / f"ablation_{name}.png",
                               log_x=name == "ranks")
                 for (name, methods), label in zip(ablations.items(), ABLATION_LABELS, strict=True)),
               plot_entropy(runs, [*ablations["phase2"].values(), *ablations["switch"].values()],
                            out / "phase2_entropy.png")]
    inference_png, inference_table = plot_inference(sorted({run.env for run in runs}), out / "inference_ms.png",
                                                      inference_rounds)
    (out / "inference.md").write_text(inference_table + "\n")
    print(f"\n{inference_table}")
    written += [inference_png, out / "inference.md"]
    if policy_episodes:
        for env in sorted({c.env for c in cells}):
            lora = sorted((c for c in cells if c.env == env and c.method == "ps+lora" and c.final()),
                          key=lambda c: c.seed)
            if lora:
                written.append(plot_policy(lora[0].path, env, out / f"policy_{env}.png", policy_episodes))
    print("\nwrote " + ", ".join(str(p) for p in [out / "marl_eval.json", *(out / n for n in tables), *written] if p))


def main() -> None:
    parser = argparse.ArgumentParser(description="Check or rewrite the tables of benchmark folders "
                                     "from their runs.json (the figures come from benchmarks/reproduce.py).")
    parser.add_argument("--check", type=Path, metavar="ROOT", help="exit 1 if a table under ROOT/<grid>/ is stale")
    parser.add_argument("--tables", type=Path, metavar="FOLDER", help="rewrite the tables of FOLDER")
    opts = parser.parse_args()
    if opts.tables:
        write_tables(opts.tables)
    if opts.check:
        problems = stale_tables(opts.check)
        print("\n".join(problems) or f"every table under {opts.check} is fresh")
        sys.exit(1 if problems else 0)
    if not (opts.tables or opts.check):
        parser.error("give --check ROOT or --tables FOLDER")


if __name__ == "__main__":
    main()
