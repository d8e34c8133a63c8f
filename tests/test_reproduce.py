"""benchmarks/reproduce.py: the smoke grid end to end (local launcher, reuse, marl-eval JSON, CIs equal
to rliable's, figures, claims), the Slurm path through submitit's local executor, and the grid's auto-switch legs."""

import json
import shutil
import sys
from dataclasses import replace

import numpy as np
import pytest
from _scripts import ROOT, reproduce_cli

sys.path.insert(0, str(ROOT / "benchmarks"))
import grid  # noqa: E402
import report  # noqa: E402
import reproduce  # noqa: E402

pytest.importorskip("matplotlib")
pytest.importorskip("submitit")

def test_smoke_grid_runs_reuses_aggregates_and_plots(smoke_grid, tmp_path):
    runs, out = smoke_grid  # conftest.py: `reproduce.py --grid smoke` with the local launcher

    merged = json.loads((out / "marl_eval.json").read_text())
    seed = merged["combat"]["3m"]["mappo_ps"]["seed_1"]
    assert {"step_count", "return", "win_rate"} <= set(seed["step_0"]) and "win_rate" in seed["absolute_metrics"]
    assert set(merged["mamujoco"]["halfcheetah2x3"]) == {"mappo_ps", "mappo_ps+lora"}
    assert set(merged["mamujoco"]["halfcheetah2x3"]["mappo_ps+lora"]) == {"seed_1", "seed_2"}
    lora = json.loads((runs / "3m__mappo__ps+lora__1__1k" / "cell.json").read_text())
    base = merged["combat"]["3m"]["mappo_ps"]["seed_1"]
    lora_curve = merged["combat"]["3m"]["mappo_ps+lora"]["seed_1"]
    assert lora["switch_step"] == lora_curve["step_0"]["step_count"]  # the paired curve starts at the switch
    assert lora_curve["step_0"] in base.values()  # ... with the base run's eval of the policy it starts from
    figures = ("learning_curves", "aggregate_scores", "params_vs_agents", "training_sps", "inference_ms", "policy_3m")
    for name in figures:
        assert (out / f"{name}.png").stat().st_size > 1000, name
    claims = (out / "claims.md").read_text()
    assert "| PS+LoRA beats PS | mappo / 3m | P(ps+lora > ps) = " in claims
    assert all(row.endswith("| too few seeds (2) |") for row in claims.splitlines()[2:])  # 2 seeds: no verdict
    assert "IQM score [95% CI]" in (out / "aggregate.md").read_text()
    seeds = (out / "seeds.md").read_text().splitlines()[2:]  # one row per env and method, 2 seeds' scores each
    assert [row.split(" | ")[:2] for row in seeds] == [["| mappo / 3m", "ps"], ["| mappo / 3m", "ps+lora"],
                                                       ["| mappo / halfcheetah2x3", "ps"],
                                                       ["| mappo / halfcheetah2x3", "ps+lora"]]
    assert all(len(row.split(" | ")[2].split(", ")) == 2 for row in seeds)
    assert "| 3m | " in (out / "inference.md").read_text()
    assert lora["train_s"] > 0 and "| mappo / 3m | ps+lora | 2 |" in (out / "methods.md").read_text()

    logs = {p: p.stat().st_mtime for p in runs.glob("*.log")}
    (out / "claims.md").unlink()
    again = reproduce_cli("--grid", "smoke", "--runs-dir", str(runs), "--out", str(out), "--no-policy-figures")
    assert again.returncode == 0, again.stderr[-3000:]
    assert {p: p.stat().st_mtime for p in runs.glob("*.log")} == logs  # every cell reused, nothing ran
    assert (out / "claims.md").read_text() == claims  # the same numbers from the results on disk

    plots = tmp_path / "plots"
    only = reproduce_cli("--grid", "smoke", "--runs-dir", str(runs), "--out", str(plots), "--plots-only",
                         "--no-policy-figures")
    assert only.returncode == 0, only.stderr[-3000:]
    assert (plots / "learning_curves.png").exists() and (plots / "claims.md").read_text() == claims


def publish_without(out, folder, missing: tuple[str, str, int]):
    """`folder` as a published copy of the grid results in `out` whose record lacks one (env, method, seed)."""
    folder.mkdir()
    for name in (report.RECORD, "marl_eval.json"):
        shutil.copy(out / name, folder / name)
    record = json.loads((folder / report.RECORD).read_text())
    record["runs"] = [r for r in record["runs"] if (r["env"], r["method"], r["seed"]) != missing]
    (folder / report.RECORD).write_text(json.dumps(record))
    return folder


def test_reuse_runs_only_the_cells_a_published_record_lacks(smoke_grid, tmp_path):
    """`--reuse FOLDER` counts the cells of a grid's runs.json as finished; a missing LoRA cell runs
    with its base PS run (it needs its switch checkpoint), and the tables come out the same."""
    _, out = smoke_grid
    folder = publish_without(out, tmp_path / "published", ("3m", "ps+lora", 2))
    runs, again = tmp_path / "runs", tmp_path / "again"
    done = reproduce_cli("--grid", "smoke", "--runs-dir", str(runs), "--reuse", str(folder), "--out", str(again),
                         "--no-policy-figures")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "6 cells reused" in done.stdout
    assert sorted(p.name for p in runs.glob("*.log")) == ["3m__mappo__ps+lora__2__1k.log", "3m__mappo__ps__2__1k.log"]
    assert (again / "aggregate.md").read_text() == (out / "aggregate.md").read_text()  # the rerun is deterministic
    assert json.loads((again / "marl_eval.json").read_text()) == json.loads((out / "marl_eval.json").read_text())
    bad = reproduce_cli("--grid", "smoke", "--runs-dir", str(runs), "--reuse", str(tmp_path / "none"), "--plan")
    assert bad.returncode != 0 and "--reuse" in bad.stderr and "runs.json" in bad.stderr


def test_parked_cells_resume_on_a_machine_without_the_run_folders(smoke_grid, tmp_path):
    """`--park` keeps what an unfinished cell needs (here a LoRA cell's base run, finished, with its
    switch checkpoint), without the pickled envs; `--restore` on another runs folder brings it back,
    so the base run counts as finished and the LoRA cell can start from it. (A run resumed without
    envs.pkl: tests/test_pettingzoo_envs.py.)"""
    runs, _ = smoke_grid
    here, parked, elsewhere = tmp_path / "here", tmp_path / "parked", tmp_path / "elsewhere"
    shutil.copytree(runs, here)
    base, lora = "3m__mappo__ps__1__1k", "3m__mappo__ps+lora__1__1k"
    shutil.rmtree(here / lora)
    small = ["--envs", "3m", "--methods", "ps", "ps+lora", "--seeds", "1", "--total-timesteps", "1200",
             "--evals-per-run", "2", "--eval-episodes", "1",
             "--extra-flags=--num-envs 2 --num-steps 100 --save-interval 1", "--no-policy-figures", "--reps", "200",
             "--out", str(tmp_path / "out")]
    done = reproduce_cli(*small, "--runs-dir", str(here), "--park", str(parked))
    assert done.returncode == 0, done.stderr[-3000:]
    assert sorted(p.name for p in parked.iterdir()) == [base]  # the missing LoRA cell needs its base run
    assert list((parked / base).glob("*switch_*/backbone.pt")) and (parked / base / "progress.csv").exists()
    assert not list(parked.rglob("envs.pkl")) and not list(parked.rglob("events.out.tfevents*"))
    again = reproduce_cli(*small, "--runs-dir", str(elsewhere), "--restore", str(parked), "--plan")
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"restored 1 cells from {parked}" in again.stdout and "2 cells, 1 finished" in again.stdout
    assert (elsewhere / base / "progress.csv").read_text() == (parked / base / "progress.csv").read_text()
    g = reproduce.Grid(["3m"], ["ps", "ps+lora"], [1], {"3m": 1200}, evals_per_run=2, eval_episodes=1,
                       flags=["--num-envs", "2", "--num-steps", "100", "--save-interval", "1"])
    cells = {c.path.name: c for c in reproduce.grid_cells(elsewhere, g)}
    assert cells[base].final() is not None and cells[lora].start() is not None  # the LoRA cell can start at once


def test_park_leaves_out_what_the_record_holds(smoke_grid, tmp_path):
    """Without a record, `--park` parks every cell, finished or not, so no result lives on one machine
    only; with `--reuse`, it leaves out and removes the cells the record holds, but keeps the base run
    that an unfinished LoRA cell (here one the record lacks) starts from."""
    runs, out = smoke_grid
    here, parked, published = tmp_path / "here", tmp_path / "parked", tmp_path / "published"
    shutil.copytree(runs, here)
    base, lora = "3m__mappo__ps__2__1k", "3m__mappo__ps+lora__2__1k"
    shutil.rmtree(here / lora)
    smoke = ["--grid", "smoke", "--runs-dir", str(here)]
    done = reproduce_cli(*smoke, "--park", str(parked))
    assert done.returncode == 0, done.stderr[-3000:]
    cells = sorted(p.name for p in here.iterdir() if (p / "checkpoints" / "latest").exists())
    assert len(cells) == 7 and sorted(p.name for p in parked.iterdir()) == cells
    publish_without(out, published, ("3m", "ps+lora", 2))
    again = reproduce_cli(*smoke, "--park", str(parked), "--reuse", str(published))
    assert again.returncode == 0, again.stderr[-3000:]
    assert sorted(p.name for p in parked.iterdir()) == [base]
    assert "parked 1 cells" in again.stdout and "removed 6 parked cells the record holds" in again.stdout


def test_slurm_launcher_through_submitit_local_executor(tmp_path):
    runs = tmp_path / "runs"
    done = reproduce_cli("--envs", "3m", "--methods", "ps", "ps+lora", "--seeds", "3", "--total-timesteps", "800",
                         "--evals-per-run", "2", "--eval-episodes", "1", "--extra-flags=--num-envs 2 --num-steps 100",
                         "--launcher", "slurm", "--submitit-cluster", "local", "--runs-dir", str(runs),
                         "--out", str(tmp_path / "out"), "--no-policy-figures")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    for method in ("ps", "ps+lora"):
        assert (runs / f"3m__mappo__{method}__3__0k" / "marl_eval.json").exists()
    assert list((runs / "submitit").glob("*_result.pkl"))  # both went through submitit jobs


def fake_run(path, steps, values, key="win_rate"):
    """A run folder as the scripts leave it: eval rows in progress.csv, `latest` at the last step."""
    (path / "checkpoints" / f"step_{steps[-1]:012d}").mkdir(parents=True, exist_ok=True)
    (path / "checkpoints" / f"step_{steps[-1]:012d}" / "backbone.pt").write_text("")
    (path / "checkpoints" / "latest").write_text(f"step_{steps[-1]:012d}")
    rows = [f"{s},{v},{v}" for s, v in zip(steps, values, strict=True)]
    (path / "progress.csv").write_text(f"time/total_timesteps,eval/episodic_return,eval/{key}\n" + "\n".join(rows))


def test_auto_switch_legs_stop_at_each_eval_until_the_rule_fires(tmp_path):
    g = reproduce.Grid(["3m"], ["ps", "ps+lora@auto", "ps+lora@0.3"], [1], {"3m": 20_000})
    base = reproduce.GridCell(tmp_path, g, "mappo", "3m", "ps", 1)
    assert base.eval_interval == 1000 and base.keeps == [6000, "auto"]
    (first, check) = grid.commands(base, tmp_path, base.extra)
    assert first[first.index("--total-timesteps") + 1] == "1000" and check == grid.CHECK_AUTO

    steps = list(range(1000, 6000, 1000))
    fake_run(base.path, steps, [0.0, 0.1, 0.4, 0.7, 0.8])
    leg, keep = grid.commands(base, tmp_path, base.extra)  # the 30% switch comes before the next eval
    assert leg[leg.index("--total-timesteps") + 1] == "6000" and keep == grid.KEEP_SWITCH

    (base.path / "switch_6000").mkdir()
    curve = [0.0, 0.1, 0.4, 0.7, 0.8, 0.85, 0.86, 0.86, 0.87]
    fired = int(grid.AUTO_SWITCH.first_switch(list(range(1000, 10_000, 1000)), curve, 20_000))
    assert 6000 <= fired < 14_000
    fake_run(base.path, list(range(1000, fired, 1000)), curve[: fired // 1000 - 1])
    grid.check_auto(base)
    assert not list(base.path.glob("auto_switch_*"))  # not yet: one more eval
    fake_run(base.path, list(range(1000, fired + 1, 1000)), curve[: fired // 1000])
    grid.check_auto(base)
    assert (base.path / f"auto_switch_{fired}").is_dir()
    (final,) = grid.commands(base, tmp_path, base.extra)  # then straight to the budget
    assert final[final.index("--total-timesteps") + 1] == "20000"

    lora = reproduce.GridCell(tmp_path, g, "mappo", "3m", "ps+lora@auto", 1)
    (cmd,) = grid.commands(lora, tmp_path, lora.extra)
    assert cmd[cmd.index("--pretrained") + 1] == str(base.path / f"auto_switch_{fired}")
    assert cmd[cmd.index("--total-timesteps") + 1] == str(20_000 - fired)


def test_verdicts_follow_the_probability_of_improvement():
    assert report.beats((0.9, 0.6, 1.0)) == "reproduced"
    assert report.beats((0.1, 0.0, 0.4)) == "not reproduced"
    assert report.beats((0.6, 0.3, 0.9)) == "inconclusive"
    assert report.close((0.45, 0.3, 0.7)) == "reproduced" and report.close((0.4, 0.1, 0.7)) == "inconclusive"
    assert report.combine(["reproduced", "inconclusive"]) == "inconclusive"
    clear = report.improvement(np.array([5.0, 6, 7, 8, 9]), np.array([0.0, 1, 2, 3, 4]), 500)
    assert clear[0] == 1.0 and clear[1] == 1.0
    assert report.score([0, 0, 1, 2, 3, 4]) == 2.5  # the mean of the last 4 evals


def test_claims_compare_lora_with_mtl_and_seps_with_seps_lora():
    base = np.array([10.0, 11, 12, 13, 14])
    offsets = {"ps": 0, "ps+lora": 1, "mtl": 50, "seps": 0, "seps+lora": 100}
    runs = [report.Run("mappo", "2s3z", method, seed, np.arange(4), np.full(4, value + offset),
                       {"actor_trainable": 100})
            for method, offset in offsets.items() for seed, value in enumerate(base)]
    rows = report.claims(runs, report.aggregate(runs, 500), 500, reproduce.ABLATIONS).splitlines()
    mtl, = [r for r in rows if r.startswith("| PS+LoRA is close to MTL | mappo / 2s3z | P(ps+lora > mtl) = 0.00")]
    seps, = [r for r in rows if r.startswith("| SePS+LoRA beats SePS | mappo / 2s3z | P(seps+lora > seps) = 1.00")]
    assert mtl.endswith("| not reproduced |") and seps.endswith("| reproduced |")
    two = [r for r in runs if r.seed < 2]  # a clear gap, but 2 seeds
    rows = report.claims(two, report.aggregate(two, 500), 500, reproduce.ABLATIONS).splitlines()
    assert all(r.endswith("| too few seeds (2) |") for r in rows[2:]) and len(rows) > 2


def test_methods_table_compares_every_method_with_ps_and_nps_and_sums_training_hours():
    base = np.array([10.0, 11, 12, 13, 14])
    offsets, params = {"ps": 0, "ps+lora": 100, "nps": 50}, {"ps": 300, "ps+lora": 420, "nps": 900}
    runs = [report.Run("mappo", "walker3x2", method, seed, np.arange(4), np.full(4, value + offset),
                       {"actor_trainable": params[method], "train_s": 720.0 * (seed + 1),
                        "entropy": [[3, 1.0 + seed], [4, 2.0 + seed]]})
            for method, offset in offsets.items() for seed, value in enumerate(base)]
    rows = report.methods_table(runs, report.aggregate(runs, 500), 500).splitlines()[2:]
    cells = {row.split(" | ")[1]: row.strip("| ").split(" | ") for row in rows}
    assert list(cells) == ["ps", "ps+lora", "nps"]
    assert cells["ps"][4:6] == ["", "0.00 [0.00, 0.00]"] and cells["nps"][4:6] == ["1.00 [1.00, 1.00]", ""]
    assert cells["ps+lora"][4:6] == ["1.00 [1.00, 1.00]", "1.00 [1.00, 1.00]"]
    assert [c[2] for c in cells.values()] == ["5", "5", "5"] and cells["ps+lora"][6] == "420"
    assert cells["ps"][7] == "4.00"  # the last eval's entropy, mean over seeds 0..4: 2, 3, 4, 5, 6
    assert cells["nps"][8] == f"{720 * 15 / 3600:.1f}"  # 720 s times 1 + 2 + ... + 5, in hours
    untimed = [replace(r, meta={k: v for k, v in r.meta.items() if k != "train_s" or r.seed})
               for r in runs]  # seed 0's cells ran before the cells recorded their training time
    rows = report.methods_table(untimed, report.aggregate(untimed, 500), 500).splitlines()[2:]
    assert all(row.endswith("|  |") for row in rows)  # unknown, not 0.0
    assert report.methods_table([replace(r, meta={}) for r in runs], report.aggregate(runs, 500), 500) == ""


def test_beyond_table_and_claims_put_each_option_against_ps_lora_and_ps():
    base = np.array([10.0, 11, 12, 13, 14])
    rows = {"ps": (0, 300, 1.0), "lora-authors": (100, 400, 0.5), "lora-bias": (200, 450, 0.6),
            "lora-alternate": (-100, 400, 0.75)}  # method: (score offset, trainable params, update s)
    runs = [report.Run("mappo", "3s5z", method, seed, np.arange(4), np.full(4, value + offset),
                       {"actor_trainable": params, "median_update_s": update})
            for method, (offset, params, update) in rows.items() for seed, value in enumerate(base)]
    agg = report.aggregate(runs, 500)
    table = report.beyond_table(runs, agg, 500, reproduce.BEYOND).splitlines()[2:]
    cells = [[c.strip() for c in row.split("|")[1:-1]] for row in table]
    assert [c[1] for c in cells] == ["PS continued", "PS+LoRA", "alternate, K = 10", "bias and LayerNorm deltas"]
    assert cells[0][4:] == ["", "", "300", ""] and cells[1][4:] == ["", "1.00 [1.00, 1.00]", "400", "1.00x"]
    assert cells[2][4:] == ["0.00 [0.00, 0.00]", "0.00 [0.00, 0.00]", "400", "1.50x"]
    assert cells[3][4:] == ["1.00 [1.00, 1.00]", "1.00 [1.00, 1.00]", "450", "1.20x"]
    claims = report.claims(runs, agg, 500, reproduce.ABLATIONS).splitlines()
    bias, = [r for r in claims if r.startswith("| bias and LayerNorm deltas beats PS+LoRA (this package's")]
    alternate, = [r for r in claims if r.startswith("| alternate, K = 10 beats PS+LoRA")]
    assert bias.endswith("| reproduced |") and alternate.endswith("| not reproduced |")
    assert not [r for r in claims if r.startswith("| PS+LoRA beats PS+LoRA")]
    assert report.beyond_table([r for r in runs if r.method != "lora-authors"], agg, 500, reproduce.BEYOND) == ""


def test_confidence_intervals_do_not_depend_on_numpy_global_random_state():
    scores = np.array([357.0, 442.1, 292.8, 544.2, 352.5])  # one score per seed
    runs = [report.Run("mappo", "walker3x2", "ps", seed, np.arange(4), np.full(4, value), {})
            for seed, value in enumerate(scores)]

    def intervals():
        return report.aggregate(runs, 2000), report.improvement(scores + 50.0, scores, 2000)

    np.random.seed(1)
    first = intervals()
    np.random.seed(2)
    assert intervals() == first


def test_vectorised_bootstrap_gives_rliables_intervals_exactly():
    """report.py computes every resample at once; rliable calls its metric once per resample. Same
    draws, same statistics: the same floats, with ties and unequal seed counts."""
    import warnings

    library, metrics = pytest.importorskip("rliable.library"), pytest.importorskip("rliable.metrics")

    def rliable_interval(score_dict, func, reps):
        np.random.seed(0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            point, ci = library.get_interval_estimates(score_dict, func, reps=reps,
                                                       random_state=np.random.RandomState(0))
        return [(point[k], ci[k][0], ci[k][1]) for k in point]

    x, y = np.array([1.0, 2.5, 2.5, 0.5, 4.0]), np.array([2.5, 1.0, 3.0])  # 5 and 3 seeds, ties
    runs = [report.Run("mappo", "3m", method, seed, np.array([100, 200, 300]), v * np.array([0.5, 1.0, 1.0]),
                       {"eval_interval": 100}) for method, values in (("ps", x), ("nps", y))
            for seed, v in enumerate(values)]
    score = {m: np.array([r.score for r in runs if r.method == m]) for m in ("ps", "nps")}  # 5/6 of x, y
    expected = rliable_interval({m: score[m][:, None] for m in ("ps", "nps")},  # in report's order
                                lambda s: np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s)]), 300)
    got = report.aggregate(runs, 300)["mappo", "3m"]
    for (point, low, high), method in zip(expected, ("ps", "nps"), strict=True):
        assert got[method]["iqm"] == (point[0], low[0], high[0])
        assert got[method]["mean"] == (point[1], low[1], high[1])
    (point, low, high), = rliable_interval({"x,y": [x[:, None], y[:, None]]},
                                           lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), 300)
    assert report.improvement(x, y, 300) == (point[0], low[0], high[0])
    table = np.array([r.values for r in runs if r.method == "ps"])[:, None, :]
    (point, low, high), = rliable_interval({"ps": table}, lambda t: np.array(
        [metrics.aggregate_iqm(t[..., j]) for j in range(t.shape[-1])]), 200)
    steps, *curve = report.curves(runs, 20 * 200)["mappo", "3m"]["ps"]
    assert list(steps) == [100, 200, 300]
    for mine, theirs in zip(curve, (point, low, high), strict=True):
        np.testing.assert_array_equal(mine, theirs)


def test_plan_counts_only_the_cells_still_to_run(tmp_path):
    g = reproduce.Grid(["3m"], ["ps"], [1, 2], {"3m": 2000})
    cells = reproduce.grid_cells(tmp_path, g)
    assert reproduce.plan(cells, 2).startswith("2 cells, 0 finished")
    fake_run(cells[0].path, [1000, 2000], [0.5, 0.75])
    assert reproduce.plan(cells, 2).startswith("2 cells, 1 finished")
    fake_run(cells[1].path, [1000, 2000], [0.5, 0.75])
    assert reproduce.plan(cells, 2) == "2 cells, 2 finished; the rest about 0.0 worker-hours: 0.0 h on 2 workers"


def test_plan_leaves_out_the_steps_a_partly_run_cell_has_done(tmp_path):
    def hours(cells):
        return float(reproduce.plan(cells, 1).split("about ")[1].split(" ")[0])

    g = reproduce.Grid(["3m"], ["ps", "ps+lora@0.5"], [1], {"3m": 40_000_000})
    base, lora = reproduce.grid_cells(tmp_path, g)
    fresh = hours([base, lora])  # 40M + 20M steps
    fake_run(base.path, [20_000_000], [0.5])  # half of PS done
    assert hours([base, lora]) == pytest.approx(fresh * 2 / 3, abs=0.1)  # it prints hours to 0.1
    fake_run(lora.path, [10_000_000], [0.5])  # and half of PS+LoRA, whose steps count from the switch
    assert hours([base, lora]) == pytest.approx(fresh / 2, abs=0.1)


def test_local_schedule_hands_out_cells_as_workers_free_up_lora_cells_first(tmp_path):
    cells = reproduce.grid_cells(tmp_path, reproduce.Grid(["3m"], ["ps", "ps+lora", "nps"], [1], {"3m": 2000}))
    started = []

    class Finished:
        def done(self):
            return True

        def result(self):
            return True

    class OneWorker(reproduce.Launcher):  # runs a cell at once as if it had trained; a base keeps its switch
        slots = 1

        def submit(self, batch):
            assert len(batch) == 1
            started.append(batch[0].method)
            for target in batch[0].keeps:
                (batch[0].path / f"switch_{target}").mkdir(parents=True)
            fake_run(batch[0].path, [1000, 2000], [0.5, 0.75])
            return [Finished()]

    assert reproduce.schedule(cells, OneWorker(), poll=0) == []
    assert started == ["ps", "ps+lora", "nps"]  # the LoRA cell, ready once PS kept its switch, before NPS


def test_report_check_finds_a_stale_table(smoke_grid, tmp_path):
    """`report.py --check` recomputes a grid's tables from its runs.json: fresh right after the grid,
    stale once a table is edited by hand, fresh again after `--tables` rewrites it."""
    _, out = smoke_grid
    folder = tmp_path / "smoke"
    folder.mkdir()
    for name in (report.RECORD, "aggregate.md", "claims.md", "seeds.md", "methods.md"):
        shutil.copy(out / name, folder / name)
    assert report.stale_tables(tmp_path) == []
    text = (folder / "claims.md").read_text()
    (folder / "claims.md").write_text(text.replace("P(", "P (", 1))  # one table cell edited by hand
    stale = report.stale_tables(tmp_path)
    assert len(stale) == 1 and "claims.md is stale" in stale[0] and "--grid smoke --plots-only" in stale[0]
    report.write_tables(folder)
    assert (folder / "claims.md").read_text() == text and report.stale_tables(tmp_path) == []


def test_paper_grid_cells_seeds_pilot_and_switch_steps(tmp_path):
    """The paper grid: cut as the issue says (no NPS, MMM2 on 3 seeds); with every method, its own
    methods per env, NPS on 3 seeds, a quarter-budget PS pilot on one seed that pairs with nothing,
    and PS+LoRA from the PS run's checkpoint at the paper's switch step."""
    g = reproduce.Grid(**reproduce.GRIDS["paper"].__dict__)
    cut = {(c.env, c.method, c.seed) for c in reproduce.grid_cells(tmp_path, g)}
    assert cut == {(env, m, s) for env, seeds in (("walker3x2", [1, 2, 3, 4, 5]), ("MMM2", [1, 2, 3]))
                   for m in ("ps", "ps+lora") for s in seeds}
    g.methods = ["ps", "ps+lora", "nps", "ps-pilot"]
    cells = {(c.env, c.method, c.seed): c for c in reproduce.grid_cells(tmp_path, g)}
    assert sorted({(env, method) for env, method, _ in cells}) == [
        ("MMM2", "ps"), ("MMM2", "ps+lora"), ("MMM2", "ps-pilot"),
        ("walker3x2", "nps"), ("walker3x2", "ps"), ("walker3x2", "ps+lora")]
    assert sorted(s for env, m, s in cells if m == "nps") == [1, 2, 3]
    assert [s for env, m, s in cells if m == "ps-pilot"] == [1] and len(cells) == 20
    pilot = cells["MMM2", "ps-pilot", 1]
    assert (pilot.budget, pilot.eval_interval, pilot.keeps, pilot.base) == (3_000_000, 200_000, [], None)
    assert pilot.path.name == "MMM2__mappo__ps-pilot__1__3000k"
    for env, step in (("walker3x2", 2_000_000), ("MMM2", 7_000_000)):
        base, lora = cells[env, "ps", 2], cells[env, "ps+lora", 2]
        assert base.keeps == [step] and (lora.switch, lora.base) == (step, base.path)
        first, keep, rest = grid.commands(base, tmp_path, base.extra)
        episodes = "10" if env == "walker3x2" else "32"
        # the preset as it is on both envs: no flag pins a network choice of an older revision
        assert first[-8:] == ["--eval-interval", "200000", "--eval-episodes", episodes, "--preset", "paper",
                              "--total-timesteps", str(step)]
        assert lora.extra == base.extra
        assert first[first.index("--rank") + 1] == "0" and keep == grid.KEEP_SWITCH  # PS, not the preset's rank
        assert rest[rest.index("--total-timesteps") + 1] == "12000000"
    # a smaller budget scales the paper's switch with it, to an eval step
    g.budgets = {"walker3x2": 1_200_000, "MMM2": 1_200_000}
    assert reproduce.GridCell(tmp_path, g, "mappo", "walker3x2", "ps+lora", 1).switch == 200_000


def test_paper_grid_cli_cut_and_every_method(tmp_path):
    """`--grid paper` plans the cut grid (16 cells); `--methods` adds NPS and the pilot, and `--seeds`
    gives every env and method the seeds it names (3 methods on each env, one seed)."""
    runs = ["--runs-dir", str(tmp_path), "--plan"]
    for flags, cells in (([], 16), (["--methods", "ps", "ps+lora", "nps", "ps-pilot", "--seeds", "1"], 6)):
        done = reproduce_cli("--grid", "paper", *flags, *runs)
        assert done.returncode == 0 and f"{cells} cells, 0 finished" in done.stdout, done.stdout + done.stderr


def test_after_a_ctrl_c_no_cell_starts_another_leg(tmp_path, monkeypatch):
    """A Ctrl-C of the grid reaches its running legs, which save and exit 0; `grid.STOP`, set by the
    grid, then keeps `run_cell` from starting the cell's next leg or keeping a switch checkpoint."""
    monkeypatch.setattr(grid, "STOP", grid.threading.Event())
    ran = []
    legs = [[sys.executable, "-c", f"open({str(tmp_path / f'leg{i}')!r}, 'w')"] for i in range(2)]
    monkeypatch.setattr(grid, "commands", lambda cell, runs_dir, extra: [legs[0], grid.KEEP_SWITCH, legs[1]])
    monkeypatch.setattr(grid, "progress", lambda cell: len(ran))
    monkeypatch.setattr(grid, "keep_checkpoint", lambda path, name: ran.append("keep"))
    real_run = grid.subprocess.run

    def run_then_ctrl_c(cmd, **kwargs):  # the Ctrl-C arrives while the first leg runs
        ran.append(cmd)
        assert len(ran) < 5, "run_cell went on after the Ctrl-C"
        grid.STOP.set()
        return real_run(cmd, **kwargs)

    monkeypatch.setattr(grid.subprocess, "run", run_then_ctrl_c)

    class Unfinished:
        path = tmp_path / "cell"

        def final(self):
            return None

    assert grid.run_cell(Unfinished(), tmp_path, [], tmp_path / "cell.log") is False
    assert ran == [legs[0]] and (tmp_path / "leg0").exists() and not (tmp_path / "leg1").exists()
