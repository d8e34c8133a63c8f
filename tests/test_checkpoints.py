"""Checkpoints: safe loading (no pickled code runs), a save order that survives a kill at any
point, and the provenance record of runs and checkpoints."""

import importlib.metadata
import io
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from _scripts import ROOT, load_script, quick_args, read_csv

from sb3_lorasa import provenance
from sb3_lorasa.checkpoints import (
    ADAPTERS_FILE,
    BACKBONE_FILE,
    LATEST_FILE,
    find_checkpoint,
    load_actor,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.policy import load_policy

mappo = load_script("mappo_lora")


class Payload:
    """Unpickling this calls `open(marker, "w")`: a file that appears only if the payload ran."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return open, (str(self.marker), "w")


def _plain_backbone() -> dict:
    return {"actor": {"w": torch.zeros(2)}, "global_step": 7, "rng": rng_state()}


@pytest.fixture(scope="module")
def ps_run(tmp_path_factory) -> Path:
    """A short phase-1 run of the MAPPO script on 3m."""
    return mappo.main(quick_args(mappo, tmp_path_factory.mktemp("runs"), "3m", "ps", total_timesteps=400))


def test_pickle_payload_control(tmp_path):
    """The payload is real: an unsafe load runs it."""
    marker = tmp_path / "ran"
    torch.save({"x": Payload(marker)}, tmp_path / "file.pt")
    torch.load(tmp_path / "file.pt", weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("where", ["adapters", "backbone"])
@pytest.mark.parametrize("reader", ["load_checkpoint", "load_actor", "load_policy", "eval_only", "pretrained"])
def test_crafted_checkpoint_is_refused_without_running_it(tmp_path, ps_run, where, reader):
    folder = tmp_path / "crafted"
    shutil.copytree(find_checkpoint(ps_run), folder)
    marker = tmp_path / "payload_ran"
    if where == "adapters":
        torch.save({"fc1": {"lora_A": Payload(marker)}}, folder / ADAPTERS_FILE)
    else:
        backbone = torch.load(folder / BACKBONE_FILE, weights_only=True)
        backbone["global_step"] = Payload(marker)
        torch.save(backbone, folder / BACKBONE_FILE)
    calls = {
        "load_checkpoint": lambda: load_checkpoint(folder),
        "load_actor": lambda: load_actor(folder),
        "load_policy": lambda: load_policy(folder),
        "eval_only": lambda: mappo.main(mappo.Args(eval_only=True, checkpoint=str(folder))),
        "pretrained": lambda: mappo.main(
            quick_args(mappo, tmp_path, "3m", "lora", total_timesteps=200, rank=2, pretrained=str(folder))
        ),
    }
    with pytest.raises(ConfigError) as err:
        calls[reader]()
    message = str(err.value)
    assert "\n" not in message and "refused" in message and f"{where}.pt" in message
    assert not marker.exists()


def test_checkpoints_load_as_weights_only(ps_run):
    folder = find_checkpoint(ps_run)
    backbone = torch.load(folder / BACKBONE_FILE, weights_only=True)
    assert backbone["global_step"] == 400
    assert not (folder / ADAPTERS_FILE).exists()  # phase 1
    assert load_checkpoint(ps_run)[2] is None  # the envs are read only on request (--resume)
    assert load_checkpoint(ps_run, env_state=True)[2] is not None


def _saved(obj) -> io.BytesIO:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    buffer.seek(0)
    return buffer


def test_rng_state_round_trips_as_plain_data():
    state = rng_state()
    expected = (torch.rand(3), np.random.rand(3), np.random.randn(), random.random())
    set_rng_state(torch.load(_saved(state), weights_only=True))
    got = (torch.rand(3), np.random.rand(3), np.random.randn(), random.random())
    assert torch.equal(expected[0], got[0]) and np.array_equal(expected[1], got[1]) and expected[2:] == got[2:]


def test_old_format_checkpoint_is_refused_for_others_but_resumable(tmp_path):
    """Older versions pickled numpy's RNG state (an array) into backbone.pt."""
    old = {**_plain_backbone(), "rng": {**rng_state(), "numpy": np.random.get_state()}}
    save_checkpoint(tmp_path, 7, old, None, None)
    with pytest.raises(ConfigError, match="older sb3-lorasa version"):
        load_checkpoint(tmp_path)
    backbone, _, _ = load_checkpoint(tmp_path, env_state=True)
    set_rng_state(backbone["rng"])


# ---- Save order ------------------------------------------------------------------------------
class Killed(BaseException):
    """Stands in for SIGKILL: nothing after it runs."""


def _kill_after(monkeypatch, n_ops: int) -> None:
    """Make the filesystem calls save_checkpoint uses die at the `n_ops`-th call."""
    count = [0]

    def dying(fn):
        def wrapper(*args, **kwargs):
            count[0] += 1
            if count[0] == n_ops:
                raise Killed
            return fn(*args, **kwargs)

        return wrapper

    for module, name in [(os, "replace"), (shutil, "rmtree"), (shutil, "copytree"), (torch, "save")]:
        monkeypatch.setattr(module, name, dying(getattr(module, name)))


@pytest.mark.parametrize("second_step", [7, 9], ids=["same-step", "next-step"])
def test_a_kill_during_save_leaves_a_complete_checkpoint(tmp_path, monkeypatch, second_step):
    for n_ops in range(1, 12):
        run_dir = tmp_path / f"kill_{n_ops}"
        save_checkpoint(run_dir, 7, {**_plain_backbone(), "global_step": 7}, {"a": torch.ones(1)}, {"envs": 1})
        with monkeypatch.context() as patch:
            _kill_after(patch, n_ops)
            try:
                save_checkpoint(run_dir, second_step, {**_plain_backbone(), "global_step": -second_step}, None, None)
            except Killed:
                pass
        backbone, adapters, env_state = load_checkpoint(run_dir, env_state=True)  # `latest` names a real folder
        if backbone["global_step"] == 7:  # the old checkpoint, whole
            assert adapters is not None and env_state == {"envs": 1}
        else:  # the new one, whole
            assert backbone["global_step"] == -second_step and adapters is None and env_state is None
        save_checkpoint(run_dir, 11, _plain_backbone(), None, None)  # the next save clears what a cut save left
        assert not list((run_dir / "checkpoints").glob(".tmp_*"))
    assert backbone["global_step"] == -second_step  # the last try was not killed


# ---- Provenance --------------------------------------------------------------------------------
def test_runs_and_checkpoints_record_provenance(ps_run):
    metadata = json.loads((ps_run / "metadata.json").read_text())
    assert set(metadata) == {"flags", "versions", "git", "hardware"}
    assert metadata["flags"]["env"] == "3m" and metadata["flags"]["num_steps"] == 50  # resolved flags
    assert metadata["flags"]["learning_rate"] == mappo.COMBAT_DEFAULTS["learning_rate"]
    packages = {"python", "torch", "numpy", "gymnasium", "gymnasium-robotics", "mujoco", "pettingzoo"}
    assert packages | {"stable-baselines3", "numba"} == set(metadata["versions"])
    assert metadata["versions"]["torch"] == torch.__version__
    assert all(metadata["versions"].values())
    assert set(metadata["git"]) == {"commit", "dirty"}
    capability = torch.backends.cpu.get_cpu_capability()  # AVX2 or AVX512: one model name may cover both
    assert metadata["hardware"] == {"cpu": provenance.cpu_model(), "cpu_capability": capability,
                                    "cpu_count": os.cpu_count(), "torch_threads": 1, "device": "cpu"}
    backbone, _, _ = load_checkpoint(ps_run)
    assert json.loads(json.dumps(backbone["metadata"])) == metadata


def test_resume_and_pretrained_warn_about_other_versions(tmp_path, capsys):
    run_dir = mappo.main(quick_args(mappo, tmp_path, "3m", "old", total_timesteps=200))
    folder = find_checkpoint(run_dir)
    backbone = torch.load(folder / BACKBONE_FILE, weights_only=True)
    backbone["metadata"]["versions"]["mujoco"] = "0.1"
    torch.save(backbone, folder / BACKBONE_FILE)
    capsys.readouterr()
    mappo.main(replace(quick_args(mappo, tmp_path, "3m", "x", total_timesteps=400), resume=str(run_dir)))
    mappo.main(quick_args(mappo, tmp_path, "3m", "lora", total_timesteps=200, rank=2, pretrained=str(folder)))
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
    mujoco = importlib.metadata.version("mujoco")
    assert warnings == [
        f"warning: --resume {run_dir} was written with other versions: mujoco 0.1 -> {mujoco}",
        f"warning: --pretrained {folder} was written with other versions: mujoco 0.1 -> {mujoco}",
    ]
    assert (run_dir / "metadata_resumed_at_200.json").exists()


# ---- SIGKILL fault injection ----------------------------------------------------------------------
def _run_until_killed(args: list[str], checkpoints: Path, kill_when) -> None:
    """Start the MAPPO script with `args` and SIGKILL it as soon as `kill_when(checkpoints)` holds."""
    process = subprocess.Popen(
        [sys.executable, str(ROOT / "algos" / "mappo_lora.py"), *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        while process.poll() is None and not kill_when(checkpoints):
            time.sleep(0.001)
        process.kill()
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == -signal.SIGKILL, err.decode()[-2000:]


def _latest_step(checkpoints: Path) -> int:
    try:
        return int((checkpoints / LATEST_FILE).read_text().strip().removeprefix("step_"))
    except (OSError, ValueError):
        return -1


@pytest.mark.slow
@pytest.mark.parametrize("env", ["3m", "walker3x2"])
def test_sigkill_and_resume_equals_an_uninterrupted_run(tmp_path, env):
    """Killed during a save (a temporary checkpoint folder exists, best effort) and mid-iteration,
    resumed each time: final weights and logged metrics equal a straight run's (15-30 s each)."""
    flags = dict(rank=4, switch_step=400, total_timesteps=1600)
    straight = mappo.main(quick_args(mappo, tmp_path, env, "straight", **flags))
    run_dir = tmp_path / "killed"
    cli = ["--env", env, "--num-envs", "4", "--num-steps", "50", "--eval-interval", "0", "--eval-episodes", "1"]
    cli += ["--rank", "4", "--switch-step", "400", "--total-timesteps", "1600", "--save-interval", "1"]
    cli += ["--no-progress-bar", "--runs-dir", str(tmp_path), "--run-name", "killed"]
    checkpoints = run_dir / "checkpoints"
    saving = lambda c: _latest_step(c) >= 400 and any(c.glob(".tmp_*")) or _latest_step(c) >= 800  # noqa: E731
    _run_until_killed(cli, checkpoints, saving)
    resumed_at = _latest_step(checkpoints)
    assert 400 <= resumed_at < 1600
    later = lambda c: _latest_step(c) > resumed_at  # noqa: E731  (killed mid-iteration, after one more save)
    _run_until_killed(["--resume", str(run_dir), "--no-progress-bar"], checkpoints, later)
    mappo.main(replace(quick_args(mappo, tmp_path, env, "x", total_timesteps=1600), resume=str(run_dir)))

    a, a_adapters, _ = load_checkpoint(straight)
    b, b_adapters, _ = load_checkpoint(run_dir)
    assert a["global_step"] == b["global_step"] == 1600
    for part in ("actor", "critic"):
        for key, value in a[part].items():
            assert torch.equal(value, b[part][key]), (part, key)
    for layer, entry in a_adapters.items():
        assert torch.equal(entry["lora_B"], b_adapters[layer]["lora_B"]), layer
    straight_rows = {row["time/total_timesteps"]: row for row in read_csv(straight)}
    last_csv = max(run_dir.glob("progress_resumed_at_*.csv"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    resumed_rows = read_csv(run_dir, last_csv.name)
    assert resumed_rows[-1]["time/total_timesteps"] == "1600"
    for row in resumed_rows:
        for key in ("losses/policy_loss", "losses/value_loss", "losses/approx_kl", "phase"):
            assert row[key] == straight_rows[row["time/total_timesteps"]][key], (row["time/total_timesteps"], key)


def test_envs_that_pickle_as_their_constructor_arguments_are_not_snapshotted():
    """gymnasium's EzPickle (PettingZoo's and mpe2's envs) rebuilds an unpickled env from its
    arguments, not reset: a resumed run starts new episodes instead of stepping that copy."""
    from faulty_envs import FaultyEnv
    from gymnasium.utils import EzPickle
    from stable_baselines3.common.vec_env import DummyVecEnv

    from envs import ArrayEnv
    from sb3_lorasa.vec_envs import env_snapshot

    class RebuiltEnv(FaultyEnv, EzPickle):
        def __init__(self):
            FaultyEnv.__init__(self)
            EzPickle.__init__(self)

    plain = DummyVecEnv([lambda: ArrayEnv(FaultyEnv())])
    assert env_snapshot(plain) == plain.envs
    assert env_snapshot(DummyVecEnv([lambda: ArrayEnv(FaultyEnv()), lambda: ArrayEnv(RebuiltEnv())])) is None
