"""Smoke, equivalence and bad-input tests of algos/mappo_lora.py (run in-process, a few thousand steps)."""

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from _scripts import ROOT, last, load_script, read_csv
from _scripts import quick_args as shared_quick_args

from sb3_lorasa.checkpoints import load_checkpoint
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.lora import agent_layers

mappo = load_script("mappo_lora")

MUJOCO, COMBAT = "halfcheetah2x3", "3m"


def quick_args(tmp_path: Path, env: str, name: str, **overrides) -> "mappo.Args":
    return shared_quick_args(mappo, tmp_path, env, name, **overrides)


@pytest.mark.parametrize("env", [MUJOCO, COMBAT])
@pytest.mark.parametrize("sharing", ["ps", "nps", "mtl"])
def test_smoke_each_sharing_mode(tmp_path, env, sharing):
    run_dir = mappo.main(quick_args(tmp_path, env, f"{env}-{sharing}", sharing=sharing))
    rows = read_csv(run_dir)
    assert len(rows) == 4  # 800 steps / (4 envs x 50 steps)
    for key in ("losses/policy_loss", "losses/value_loss", "losses/entropy", "eval/episodic_return"):
        assert np.isfinite(last(rows, key)), key
    if env == COMBAT:
        assert 0.0 <= last(rows, "eval/win_rate") <= 1.0
    trainable = last(rows, "params/actor_trainable")
    ps_actor = mappo.make_actor(*_spec_and_args(env, "ps"), "cpu")
    ps_params = sum(p.numel() for p in ps_actor.parameters())
    if sharing == "ps":
        assert trainable == ps_params
    else:
        assert trainable > ps_params  # per-agent copies of (some) layers


def _spec_and_args(env: str, sharing: str):
    from sb3_lorasa.vec_envs import EnvSpec, make_array_env

    return EnvSpec.of(make_array_env(env)), mappo.Args(env=env, sharing=sharing)


@pytest.mark.parametrize("env", [MUJOCO, COMBAT])
def test_lora_switch_keeps_policy_and_trains_only_adapters(tmp_path, env):
    run_dir = mappo.main(quick_args(tmp_path, env, "switch", rank=8, switch_step=400))
    rows = read_csv(run_dir)
    assert [int(float(r["phase"])) for r in rows] == [1, 1, 2, 2]
    assert last(rows, "lora/switch_max_output_diff") < 1e-5
    spec, args = _spec_and_args(env, "ps")
    # The default phase 2: on MaMuJoCo the narrow layers (std, 3-action mean head) hold full-rank deltas
    full = {"head.mean", "head.std_logit"} if env == MUJOCO else set()
    n_extra = spec.n_agents * sum(
        layer.in_features * layer.out_features if name in full else 8 * (layer.in_features + layer.out_features)
        for name, layer in agent_layers(mappo.make_actor(spec, args, "cpu")).items()
    )
    assert last(rows, "params/actor_trainable") == n_extra

    # Phase 2 from a saved PS checkpoint: the backbone must come out bit-identical.
    ps_dir = mappo.main(quick_args(tmp_path, env, "ps", total_timesteps=400))
    lora_dir = mappo.main(quick_args(tmp_path, env, "lora", rank=8, pretrained=str(ps_dir)))
    ps_backbone, _, _ = load_checkpoint(ps_dir)
    backbone, adapters, _ = load_checkpoint(lora_dir)
    assert backbone["phase"] == 2
    for key, value in ps_backbone["actor"].items():
        assert torch.equal(value, backbone["actor"][key]), key
    assert any(not torch.equal(ps_backbone["critic"][k], v) for k, v in backbone["critic"].items())
    adaptable = set(agent_layers(mappo.make_actor(spec, args, "cpu")))
    assert set(adapters) == adaptable  # every layer: MaMuJoCo's head is head.mean and head.std_logit
    assert ("head.std_logit" in adaptable) == (env == MUJOCO)
    for name, entry in adapters.items():  # the adapter file holds only adapters, and they trained
        if name in full:
            assert set(entry) == {"delta"} and entry["delta"].abs().max() > 0
        else:
            assert set(entry) == {"lora_A", "lora_B", "alpha"} and (entry["lora_B"] @ entry["lora_A"]).abs().max() > 0


AUTHORS_PHASE2 = dict(lora_init="authors", lora_full_rank="narrow", ratio="per-dim")


LORALIB_PHASE2 = dict(lora_init="peft", lora_full_rank="none")


AUTHORS_SETUP = dict(AUTHORS_PHASE2, critic="recurrent", layer_norm="every-layer")  # and their networks


@pytest.mark.parametrize("env, options", [(COMBAT, {}), ("walker3x2", LORALIB_PHASE2), ("walker3x2", AUTHORS_SETUP)])
def test_resume_equals_straight_run(tmp_path, env, options):
    """N steps, stop, resume to 2N == 2N straight (the run switches to LoRA in the first half).
    On MaMuJoCo the envs are restored mid-episode from envs.pkl. With the authors' setup the std and
    the mean head hold full-rank deltas, the ratio is per action dim, and the recurrent critic's
    hidden state is restored too."""
    common = dict(rank=4, switch_step=400, **options)
    straight = mappo.main(quick_args(tmp_path, env, "straight", total_timesteps=1600, **common))
    first = mappo.main(quick_args(tmp_path, env, "halves", total_timesteps=800, **common))
    resumed = mappo.main(replace(quick_args(tmp_path, env, "ignored", total_timesteps=1600), resume=str(first)))
    assert resumed == first
    a, a_adapters, _ = load_checkpoint(straight)
    b, b_adapters, _ = load_checkpoint(resumed)
    assert a["global_step"] == b["global_step"] == 1600
    for part in ("actor", "critic"):
        for key, value in a[part].items():
            assert torch.equal(value, b[part][key]), (part, key)
    if env != COMBAT:  # walker's 3 actions < rank 4: the mean head is a narrow layer
        assert ("delta" in a_adapters["head.mean"]) == (options.get("lora_full_rank") == "narrow")
    for layer, entry in a_adapters.items():
        assert entry.keys() == b_adapters[layer].keys()
        for key, value in entry.items():
            assert torch.equal(value, b_adapters[layer][key]) if key != "alpha" else value == b_adapters[layer][key]
    assert a["value_norm"] == b["value_norm"]
    straight_rows = read_csv(straight)
    resumed_rows = read_csv(resumed, "progress_resumed_at_800.csv")
    for key in ("losses/policy_loss", "losses/value_loss", "losses/approx_kl", "eval/episodic_return"):
        assert last(straight_rows, key) == last(resumed_rows, key), key


def test_eval_only_merges_adapters(tmp_path, capsys):
    run_dir = mappo.main(quick_args(tmp_path, COMBAT, "for-eval", rank=4, switch_step=400))
    capsys.readouterr()
    mappo.main(mappo.Args(eval_only=True, checkpoint=str(run_dir), eval_episodes=2))
    out = capsys.readouterr().out
    assert "eval (3m, ps+lora4, step 800)" in out and "win_rate" in out
    mappo.main(mappo.Args(eval_only=True, checkpoint=str(run_dir), capture_gif=True))
    assert list(run_dir.glob("eval_800.gif"))


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(env="no_such_env"), "unknown env 'no_such_env'"),
        (dict(rank=-1), "--rank must be >= 0"),
        (dict(rank=8, switch_step=10_000), "--switch-step (10000) must lie in"),
        (dict(num_steps=55), "multiple of --chunk-len"),
        (dict(lora_layers=("fc1", "fc9")), "--lora-layers: unknown ['fc9']"),
        (dict(env=COMBAT, ratio="per-dim"), "--ratio per-dim needs continuous actions"),
        (dict(critic="recurrent", rank=4, lora_critic="frozen"), "--lora-critic adapts the MLP critic"),
    ],
)
def test_bad_flags_raise_config_error(tmp_path, overrides, message):
    with pytest.raises(ConfigError) as err:
        mappo.main(quick_args(tmp_path, overrides.pop("env", COMBAT), "bad", **overrides))
    assert message in str(err.value)


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal on a machine without CUDA")
def test_device_cuda_without_a_gpu_is_a_one_line_error(tmp_path):
    with pytest.raises(ConfigError, match="--device cuda: no CUDA device is available"):
        mappo.main(quick_args(tmp_path, COMBAT, "cuda", device="cuda"))


def test_checkpoint_from_another_env_is_refused(tmp_path):
    ps_dir = mappo.main(quick_args(tmp_path, COMBAT, "3m-ps", total_timesteps=200))
    with pytest.raises(ConfigError, match=r"\(trained on 3m\) does not fit 8m: obs_dim is 30 there, 80 here"):
        mappo.main(quick_args(tmp_path, "8m", "8m-lora", rank=4, pretrained=str(ps_dir)))
    with pytest.raises(ConfigError, match="no checkpoint found"):
        mappo.main(mappo.Args(eval_only=True, checkpoint=str(tmp_path / "missing")))


def test_cli_prints_one_line_errors(tmp_path):
    result = subprocess.run(
        [sys.executable, str(ROOT / "algos" / "mappo_lora.py"), "--env", "nope", "--runs-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1
    assert result.stderr.strip().count("\n") == 0 and result.stderr.startswith("error: unknown env 'nope'")


def nan_reward_env():
    """A combat env whose rewards turn huge after 300 steps: finite, so the env checks pass them, but
    their squares overflow the value normaliser, and the losses turn NaN (for the NaN-loss test)."""
    from envs.combat import combat_env

    env = combat_env("3m")
    step = env.step
    calls = [0]

    def poisoned(actions):
        obs, rewards, terms, truncs, infos = step(actions)
        calls[0] += 1
        if calls[0] > 300 // 4:  # each of the 4 vec envs steps its own copy
            rewards = {agent: 1e38 for agent in rewards}
        return obs, rewards, terms, truncs, infos

    env.step = poisoned
    return env


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path):
    args = quick_args(tmp_path, "test_mappo:nan_reward_env", "nan", total_timesteps=800)
    with pytest.raises(mappo.NonFiniteLoss, match="non-finite loss"):
        mappo.main(args)
    backbone, _, _ = load_checkpoint(tmp_path / "nan")
    assert backbone["global_step"] == 200
    assert all(torch.isfinite(v).all() for v in backbone["actor"].values())


def train_with_defaults(tmp_path: Path, env: str, total_timesteps: int) -> list[dict]:
    """A seed-1 MAPPO PS run with the script's defaults, evaluated (10 greedy episodes) at the end."""
    args = mappo.Args(env=env, seed=1, total_timesteps=total_timesteps, eval_interval=0, progress_bar=False,
                      runs_dir=str(tmp_path), run_name=f"learn-{env}")
    return read_csv(mappo.main(args))


@pytest.mark.slow
def test_ps_learns_3m(tmp_path):
    """PS reaches a greedy win rate of at least 0.8 on 3m, SMAC's easiest map, within 300k env
    steps (about 2 minutes on one core). Measured with seed 1: 0.81 at 100k, 1.0 from 150k on (32
    episodes per evaluation). Before the start layout changed, 3m stayed at 0.5-0.7 through 1.1M
    steps, so this catches a regression of the combat path.
    """
    assert last(train_with_defaults(tmp_path, "3m", 300_000), "eval/win_rate") >= 0.8


@pytest.mark.slow
def test_ps_learns_2s3z(tmp_path):
    """PS reaches a greedy win rate of at least 0.8 on 2s3z within 300k env steps (about 3 minutes
    on one core). Measured with seed 1: 1.0 at 100k, 0.84 at 150k, 1.0 from 200k on (32 episodes
    per evaluation).
    """
    assert last(train_with_defaults(tmp_path, "2s3z", 300_000), "eval/win_rate") >= 0.8


@pytest.mark.slow
def test_ps_learns_halfcheetah2x3(tmp_path):
    """PS reaches a greedy return of at least 500 on halfcheetah2x3 within 300k env steps (about
    2 minutes on one core). Measured with seed 1: 1936 at 300k (seed 2: 1930). The head before the
    paper's sigmoid std peaked at 177 by 300k steps, and 1 minibatch per epoch (the default before
    4) reached 212 / 654, so this catches a regression of the continuous-action path.
    """
    assert last(train_with_defaults(tmp_path, "halfcheetah2x3", 300_000), "eval/episodic_return") >= 500
