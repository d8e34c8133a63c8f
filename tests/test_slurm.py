"""`benchmarks/reproduce.py --launcher slurm` against a real Slurm cluster (`benchmarks/local_slurm.sh start`).

The smoke grid through Slurm equals the local launcher's; a job killed with SIGKILL, a cancelled job
and an accounting that never answers each end in a clear report within a bounded time, keeping every
finished cell. Without a cluster these tests skip, except in CI (`CI` set), where they fail. The
one-line errors for a bad Slurm set-up use stand-in commands and run anywhere.
"""

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _scripts import ROOT, reproduce_cli

pytest.importorskip("matplotlib")
pytest.importorskip("submitit")

JOB_NAME = "lorasa-repro"  # reproduce.py's job name


def cluster_answers() -> bool:
    try:
        return subprocess.run(["sinfo", "-h"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


@pytest.fixture(scope="module")
def cluster():
    if not cluster_answers():
        if os.environ.get("CI"):
            pytest.fail("CI: no Slurm cluster answers (sinfo); .ci/run starts one with benchmarks/local_slurm.sh start")
        pytest.skip("no Slurm cluster answers; start one with benchmarks/local_slurm.sh start")
    yield
    subprocess.run(["scancel", "--name", JOB_NAME], capture_output=True)  # nothing of ours is left running


def small_grid(runs: Path, seeds: str, budget: int) -> list[str]:
    return ["--envs", "3m", "--methods", "ps", "--seeds", *seeds.split(), "--total-timesteps", str(budget),
            "--evals-per-run", "2", "--eval-episodes", "1", "--launcher", "slurm", "--runs-dir", str(runs),
            "--out", str(runs.parent / "out"), "--no-policy-figures",
            "--extra-flags=--num-envs 2 --num-steps 100 --save-interval 1"]


def our_jobs() -> dict[str, str]:
    """{job id: state} of this test's jobs in the queue."""
    out = subprocess.run(["squeue", "-h", "--name", JOB_NAME, "-o", "%i %T"], capture_output=True, text=True).stdout
    return dict(line.split() for line in out.splitlines())


def test_smoke_grid_through_slurm_equals_the_local_launcher(cluster, smoke_grid, tmp_path):
    local_runs, local_out = smoke_grid
    runs, out = tmp_path / "runs", tmp_path / "out"
    start = time.perf_counter()
    done = reproduce_cli("--grid", "smoke", "--launcher", "slurm", "--runs-dir", str(runs), "--out", str(out),
                         "--policy-episodes", "1", timeout=600)
    wall = time.perf_counter() - start
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    n_cells = len(list(local_runs.glob("*.log")))
    assert len(list((runs / "submitit").glob("*_result.pkl"))) == n_cells == 8  # every cell was a Slurm job
    assert json.loads((out / "marl_eval.json").read_text()) == json.loads((local_out / "marl_eval.json").read_text())
    for table in ("aggregate.md", "claims.md"):
        assert (out / table).read_text() == (local_out / table).read_text(), table
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in local_out.iterdir())
    print(f"smoke grid through Slurm: {wall:.0f} s")


def test_killed_and_cancelled_jobs_are_reported_and_a_rerun_submits_only_them(cluster, tmp_path):
    runs = tmp_path / "runs"
    args = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), *small_grid(runs, "1 2 3", 8000),
            "--poll", "0.2", "--reps", "200"]
    grid = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[tuple[float, str]] = []  # (when, line) of the grid's output
    reader = threading.Thread(target=lambda: lines.extend((time.monotonic(), line) for line in grid.stdout))
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while not (running := [j for j, state in our_jobs().items() if j.endswith("_1") and state == "RUNNING"]):
            assert time.monotonic() < deadline and grid.poll() is None, "seed 2's job never ran"
            time.sleep(0.2)
        array = running[0].split("_")[0]
        subprocess.run(["scancel", "--signal=KILL", "--full", f"{array}_1"], check=True)  # seed 2: SIGKILL
        subprocess.run(["scancel", f"{array}_2"], check=True)  # seed 3: cancelled, pending or running
        killed_at = time.monotonic()
        grid.wait(timeout=300)
    finally:
        grid.kill()
        reader.join()
    output = "".join(line for _, line in lines)
    assert grid.returncode == 1, output[-3000:]
    for seed in (2, 3):
        name = f"3m__mappo__ps__{seed}__8k"
        when, line = next((t, line) for t, line in lines if line.startswith(f"FAILED {name}"))
        assert when - killed_at < 30, line  # reported within a bounded time, while seed 1 still runs
        assert f"log: {runs / name}.log" in line, line
        # the job is named; its sacct state follows when sacct had it before the job's result file
        # appeared (a killed job's submitit wrapper may write one at once), so it may be missing
        assert re.search(rf"Slurm job {array}_{seed - 1}( [A-Z_]+)?, job log ", line), line
    assert "error: 2 cells failed: 3m__mappo__ps__2__8k, 3m__mappo__ps__3__8k" in output
    finished = runs / "3m__mappo__ps__1__8k"
    assert (finished / "marl_eval.json").exists()
    kept = {p: p.stat().st_mtime for p in finished.rglob("*")}
    results = set((runs / "submitit").glob("*_result.pkl"))  # a cancelled job may leave one too

    again = reproduce_cli(*small_grid(runs, "1 2 3", 8000), timeout=300)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert {p: p.stat().st_mtime for p in finished.rglob("*")} == kept  # the finished cell was not run again
    assert len(set((runs / "submitit").glob("*_result.pkl")) - results) == 2  # the 2 missing cells, no more
    for seed in (2, 3):
        assert (runs / f"3m__mappo__ps__{seed}__8k" / "marl_eval.json").exists()


def test_an_accounting_that_never_answers_stops_the_wait(cluster, tmp_path):
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "sacct").write_text("#!/bin/sh\necho 'sacct: error: slurmdbd: Connection refused' >&2\nexit 1\n")
    (fake / "sacct").chmod(0o755)
    env = {**os.environ, "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}"}
    start = time.monotonic()
    done = reproduce_cli(*small_grid(tmp_path / "runs", "1", 100_000), "--slurm-timeout", "3", timeout=120, env=env)
    assert time.monotonic() - start < 60
    assert done.returncode == 1
    message = done.stderr.strip().splitlines()[-1]
    assert message.startswith("error: Slurm's accounting (sacct) has not answered for ")
    assert "slurmdbd: Connection refused" in message and "the same command submits the rest" in message


def stand_ins(tmp_path: Path, **scripts: str) -> dict:
    """An environment whose PATH holds only these stand-in commands."""
    folder = tmp_path / "bin"
    folder.mkdir()
    for name, body in scripts.items():
        (folder / name).write_text(f"#!/bin/sh\n{body}\n")
        (folder / name).chmod(0o755)
    return {**os.environ, "PATH": str(folder)}


@pytest.mark.parametrize("flags, scripts, message", [
    ([], {}, "error: --launcher slurm: sbatch is not on PATH"),
    (["--time", "1"], {"sbatch": "exit 1"}, "error: --time 1: submitit signals a job 90 s before its time limit"),
    (["--partition", "gpu"], {"sbatch": "exit 1", "sinfo": "echo debug; echo long"},
     "error: --partition gpu: no such Slurm partition; this cluster has: debug, long"),
])
def test_bad_slurm_set_ups_are_one_line_errors(tmp_path, flags, scripts, message):
    done = reproduce_cli(*small_grid(tmp_path / "runs", "1", 800), *flags, timeout=120,
                         env=stand_ins(tmp_path, **scripts))
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1].startswith(message), done.stderr[-2000:]
    assert not (tmp_path / "runs").exists()  # nothing was submitted


class StandInJob:
    """What the launcher reads of a submitit job: its id and where its result would be."""

    def __init__(self, job_id: str, folder: Path) -> None:
        self.job_id = job_id
        self.paths = type("Paths", (), {"result_pickle": folder / f"{job_id}_result.pkl"})()


def test_a_task_that_squeue_still_holds_has_not_ended_whatever_sacct_says(tmp_path, monkeypatch):
    # After a task of an array is cancelled, sacct can show another task, still pending, as
    # CANCELLED through their shared pending record; the controller (squeue) knows better.
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import reproduce

    sacct, squeue = tmp_path / "sacct.txt", tmp_path / "squeue.txt"
    commands = stand_ins(tmp_path, sacct=f"/bin/cat {sacct}", squeue=f"/bin/cat {squeue}", srun="exit 0")
    monkeypatch.setenv("PATH", commands["PATH"])  # srun: submitit looks for it
    launcher = reproduce.SubmititLauncher(tmp_path / "submitit", "slurm", None, 60, 1)
    jobs = [StandInJob(f"7_{i}", tmp_path) for i in range(3)]
    readings = [  # (sacct, squeue) per poll
        ("7_[0,2]|CANCELLED by 0\n7_1|RUNNING\n", "7_0|PENDING\n7_1|RUNNING\n"),
        ("7_[0,2]|CANCELLED by 0\n7_1|RUNNING\n", "7_0|PENDING\n7_1|RUNNING\n"),
        ("7_0|RUNNING\n7_1|COMPLETED\n7_2|CANCELLED by 0\n", "7_0|RUNNING\n"),
        ("7_0|RUNNING\n7_1|COMPLETED\n7_2|CANCELLED by 0\n", "7_0|RUNNING\n"),
        ("7_0|COMPLETED\n7_1|COMPLETED\n7_2|CANCELLED by 0\n", "7_0|COMPLETING\n"),
        ("7_0|COMPLETED\n7_1|COMPLETED\n7_2|CANCELLED by 0\n", ""),
        ("7_0|COMPLETED\n7_1|COMPLETED\n7_2|CANCELLED by 0\n", ""),
    ]
    done = []
    for accounting, queue in readings:
        sacct.write_text(accounting)
        squeue.write_text(queue)
        launcher.refresh(jobs)
        done.append([launcher.done(job) for job in jobs])
    assert done == [[False, False, False], [False, False, True], [False, False, True], [False, True, True],
                    [False, True, True], [False, True, True], [True, True, True]]  # ended: twice in a row
    log = (tmp_path / "submitit" / "slurm_states.log").read_text().splitlines()
    assert [line.split(" ", 2)[2] for line in log if " 7_0 " in line] == [
        "7_0 sacct CANCELLED squeue PENDING", "7_0 sacct RUNNING squeue RUNNING",
        "7_0 sacct COMPLETED squeue COMPLETING", "7_0 sacct COMPLETED squeue -"]
