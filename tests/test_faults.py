"""Faults from outside the package: a user env that misbehaves, a dying vec-env worker, a full disk and a
read-only folder. Each ends in a one-line error (or the user's own traceback) whose last line names the
last complete checkpoint and the `--resume` command, and every file written before the fault stays
intact and resumable."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _scripts import ROOT
from faulty_envs import AT, FaultyEnv

from envs import ArrayEnv, EnvOutputError
from sb3_lorasa.checkpoints import find_checkpoint, load_checkpoint

ENV_FAULTS = {  # fault -> what the one-line error says after "env 'faulty', step 30, "
    "nan_obs": "agent 'b': observation contains NaN or inf",
    "obs_shape": "agent 'a': observation has shape (7,), expected 4 values",
    "obs_dtype": "agent 'a': observation has dtype <U1, expected real numbers",
    "nan_state": "state contains NaN or inf",
    "state_shape": "state has 5 values, expected 8",
    "nan_reward": "agent 'a': reward nan is not a finite number",
    "no_flags": "agent 'b': no truncated flag for an agent that acted",
    "vanish": "agent 'b': vanished from the observations without terminating or truncating",
    "joins": "agent 'b': joined after reset(); this package trains a fixed team of agents",
    "stranger": "agent 'stranger': is not in possible_agents; this package trains a fixed team of agents",
    "mask_shape": "agent 'a': action mask has shape (5,), expected (3,): one entry per action",
    "mask_empty": "agent 'b': action mask allows no action",
}


@pytest.mark.parametrize("fault", ENV_FAULTS)
def test_each_bad_env_output_is_one_line_naming_env_step_and_agent(fault):
    env = ArrayEnv(FaultyEnv(fault), name="faulty")
    env.reset(seed=0)
    for _ in range(AT - 1):
        env.step(np.ones(2, np.int64))
    with pytest.raises(EnvOutputError) as err:
        env.step(np.ones(2, np.int64))
    message = str(err.value)
    assert message == f"env 'faulty', step {AT}, {ENV_FAULTS[fault]}" or message.startswith(
        f"env 'faulty', step {AT}, {ENV_FAULTS[fault]}: "), message
    assert "\n" not in message


def test_a_well_behaved_env_passes_and_checks_can_be_turned_off():
    env = ArrayEnv(FaultyEnv("none"), name="fine")
    env.reset(seed=0)
    for _ in range(250):
        *_, terminated, truncated, _ = env.step(np.ones(2, np.int64))
        if terminated or truncated:
            env.reset()
    unchecked = ArrayEnv(FaultyEnv("nan_obs"), check_outputs=False)
    unchecked.reset(seed=0)
    for _ in range(AT):
        obs, *_ = unchecked.step(np.ones(2, np.int64))
    assert np.isnan(obs["obs"][1, 2])


def train(tmp_path: Path, env: str, *flags: str, timeout: int = 300, runs: Path | None = None):
    """`algos/mappo_lora.py` in a process, 2 envs x 10 steps an iteration, a checkpoint each."""
    cmd = [sys.executable, str(ROOT / "algos" / "mappo_lora.py"), "--env", env, "--num-envs", "2",
           "--num-steps", "10", "--save-interval", "1", "--eval-interval", "0", "--eval-episodes", "1",
           "--no-progress-bar", "--runs-dir", str(runs or tmp_path), "--run-name", "run", *flags]
    env_vars = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env_vars, cwd=tmp_path)


def last_lines(done: subprocess.CompletedProcess, n: int = 2) -> list[str]:
    return done.stderr.strip().splitlines()[-n:]


def resume_hint(run_dir: Path) -> str:
    return f"the last complete checkpoint is {find_checkpoint(run_dir)}; resume with: " \
           f"python algos/mappo_lora.py --resume {run_dir}"


@pytest.mark.parametrize("fault", ["nan_obs", "obs_shape"])
def test_a_bad_env_output_stops_training_in_one_line_with_the_resume_command(tmp_path, fault):
    done = train(tmp_path, f"faulty_envs:{fault}", "--total-timesteps", "200")
    assert done.returncode == 1
    error, hint = last_lines(done)
    assert error.startswith(f"error: env 'faulty_envs:{fault}', step {AT}, {ENV_FAULTS[fault]}"), done.stderr[-2000:]
    assert hint == resume_hint(tmp_path / "run")
    assert load_checkpoint(tmp_path / "run")[0]["global_step"] == 40  # 2 iterations of 20 steps before step 30


def test_an_env_that_raises_shows_its_traceback_then_the_resume_command(tmp_path):
    done = train(tmp_path, "faulty_envs:raise", "--total-timesteps", "200")
    assert done.returncode == 1
    assert "RuntimeError: simulator crashed" in done.stderr
    assert last_lines(done, 1) == [resume_hint(tmp_path / "run")]


def test_a_killed_subproc_worker_is_named_at_once_not_a_hang(tmp_path):
    done = train(tmp_path, "faulty_envs:sigkill", "--total-timesteps", "200", "--vec-env", "subproc", timeout=120)
    assert done.returncode == 1
    error, hint = last_lines(done)
    assert error.startswith("error: --vec-env subproc: worker 0 (pid "), done.stderr[-2000:]
    assert "killed by SIGKILL)" in error
    assert error.endswith("died while stepping the envs")
    assert hint == resume_hint(tmp_path / "run")


def checkpoint_files(run_dir: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in sorted((run_dir / "checkpoints").rglob("*")) if p.is_file()}


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs (needs root and permission to mount: CI runs as root)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({made.stderr.strip() or 'not root'})")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def resume(run_dir: Path, total: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "algos" / "mappo_lora.py"), "--resume", str(run_dir),
                           "--total-timesteps", str(total), "--no-progress-bar"], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT / "tests")})


def test_a_full_disk_is_one_line_and_keeps_the_last_checkpoint(tmp_path, small_disk):
    run_dir = small_disk / "run"
    assert train(tmp_path, "faulty_envs:none", "--total-timesteps", "100", runs=small_disk).returncode == 0
    files, names = checkpoint_files(run_dir), sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    filler = small_disk / "filler"  # leave 100 KB: too little for the next checkpoint
    filler.write_bytes(b"\0" * (shutil.disk_usage(small_disk).free - 100_000))
    done = resume(run_dir, 200)
    assert done.returncode == 1
    error, hint = last_lines(done)
    assert error.startswith(f"error: no space left on device while writing checkpoint {run_dir}"), done.stderr[-2000:]
    assert hint == resume_hint(run_dir)
    assert checkpoint_files(run_dir) == files  # `latest` and the checkpoint it names are untouched
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == names  # no partial folder left

    filler.unlink()
    resumed = resume(run_dir, 200)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert load_checkpoint(run_dir)[0]["global_step"] == 200


def test_a_read_only_run_folder_is_one_line_and_keeps_the_checkpoint(tmp_path, small_disk):
    run_dir = small_disk / "run"
    assert train(tmp_path, "faulty_envs:none", "--total-timesteps", "100", runs=small_disk).returncode == 0
    files = checkpoint_files(run_dir)
    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    done = resume(run_dir, 200)
    assert done.returncode == 1
    assert last_lines(done, 1) == [f"error: read-only file system while writing the run's metadata in {run_dir}"]
    subprocess.run(["mount", "-o", "remount,rw", str(small_disk)], check=True)
    assert checkpoint_files(run_dir) == files
