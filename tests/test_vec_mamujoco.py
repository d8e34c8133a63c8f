"""The vectorised MaMuJoCo env (`envs.vec_mamujoco.VecMaMuJoCoEnv`) against its reference, SB3's
`DummyVecEnv` of `ArrayEnv(MaMuJoCoEnv)`: the same outputs bit for bit for the same seeds and actions
(through terminations, time limits and auto-resets), bad input, pickling, the SB3 VecEnv API, and
MAPPO on it (resume included)."""

import copy
import pickle
from dataclasses import replace

import cloudpickle
import numpy as np
import pytest
import torch
from _scripts import load_script, quick_args, read_csv
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

import envs
from envs import ArrayEnv
from envs.mamujoco import mamujoco_env
from envs.vec_mamujoco import VecMaMuJoCoEnv, vec_mamujoco_env
from sb3_lorasa.checkpoints import load_checkpoint
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.vec_envs import env_snapshot, make_vec_env

mappo = load_script("mappo_lora")


def _pair(name: str, n_envs: int, seed: int, **options) -> tuple[VecEnv, VecEnv]:
    """(reference, vectorised) for the scenario as the training scripts make it, seeded `seed + i`."""
    ref = make_vec_env(name, n_envs, seed, "dummy", options=options)
    new = make_vec_env(name, n_envs, seed, "auto", options=options)
    assert isinstance(ref, DummyVecEnv) and isinstance(new, VecMaMuJoCoEnv)
    return ref, new


def _assert_identical(a, b, where: str) -> None:
    """Equal values of the same types, bit for bit (arrays: dtype, shape and bytes), dict keys in order."""
    if isinstance(a, dict):
        assert list(a) == list(b), (where, list(a), list(b))
        for key in a:
            _assert_identical(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, np.ndarray):
        assert type(b) is np.ndarray and a.dtype == b.dtype and a.shape == b.shape, where
        assert a.tobytes() == b.tobytes(), where
    else:
        assert type(a) is type(b) and a == b, (where, a, b)


def _random_actions(rng: np.random.Generator, venv: VecEnv) -> np.ndarray:
    return rng.uniform(-1, 1, (venv.num_envs, *venv.action_space.shape)).astype(np.float32)


def _run_both(ref: VecEnv, new: VecEnv, steps: int, seed: int) -> dict[str, int]:
    """Step both with the same random actions and check every output; count the episode ends. The
    previous step's infos are checked again after the next step (no info value changed since)."""
    rng = np.random.default_rng(seed)
    _assert_identical(dict(ref.reset()), new.reset(), "reset")
    seen = {"terminations": 0, "time_limits": 0}
    before = None
    for t in range(steps):
        actions = _random_actions(rng, ref)
        ref_obs, ref_rewards, ref_dones, ref_infos = ref.step(actions)
        new_obs, new_rewards, new_dones, new_infos = new.step(actions)
        _assert_identical(dict(ref_obs), new_obs, f"step {t}, obs")
        _assert_identical(ref_rewards, new_rewards, f"step {t}, rewards")
        _assert_identical(ref_dones, new_dones, f"step {t}, dones")
        for e, (x, y) in enumerate(zip(ref_infos, new_infos, strict=True)):
            _assert_identical(x, y, f"step {t}, info of env {e}")
        if before is not None:
            for e, (x, y) in enumerate(zip(*before, strict=True)):
                _assert_identical(x, y, f"step {t - 1}, info of env {e}, a step later")
        before = ref_infos, new_infos
        time_limits = sum(info["TimeLimit.truncated"] for info in ref_infos)
        seen["time_limits"] += time_limits
        seen["terminations"] += int(ref_dones.sum()) - time_limits
    return seen


@pytest.mark.parametrize(
    "name, limit, ends",
    [
        ("halfcheetah2x3", 40, "time_limits"),
        ("walker3x2", 1000, "terminations"),
        ("walker3x2", 12, "both"),
        ("ant4x2", 30, "time_limits"),
        ("mamujoco:Hopper-3x1", 25, "both"),
        ("mamujoco:Reacher-2x1", 20, "time_limits"),  # its observations are not a gather (sin/cos)
        ("humanoid9|8", 20, "both"),  # the global state as observation; arrays in its infos
    ],
)
def test_same_outputs_as_dummy_vec_env(name, limit, ends):
    ref, new = _pair(name, 3, seed=7, max_episode_steps=limit)
    seen = _run_both(ref, new, steps=100, seed=1)
    if ends in ("terminations", "both"):
        assert seen["terminations"] >= 3, seen
    if ends in ("time_limits", "both"):
        assert seen["time_limits"] >= 3, seen


def test_seeding_follows_dummy_vec_env():
    """reset() after seed(s) restarts env i from seed s + i; a reset without seed() goes on with
    each env's generator."""
    ref, new = _pair("walker3x2", 2, seed=0)
    assert new.seed(7) == ref.seed(7) == [7, 8]
    _assert_identical(dict(ref.reset()), new.reset(), "seeded")
    _assert_identical(dict(ref.reset()), new.reset(), "unseeded")
    other = vec_mamujoco_env("walker3x2", 2, agent_id=False)
    other.seed(7)
    _assert_identical(other.reset(), _pair("walker3x2", 2, seed=7)[1].reset(), "a new env seeded alike")
    assert not np.array_equal(new.reset()["obs"][0], new.reset()["obs"][1])


@pytest.mark.parametrize("copy_env", ["pickle", "cloudpickle", "deepcopy"])
def test_a_copied_env_continues_exactly(copy_env):
    """A copy taken mid-episode goes on as the original, through later (unseeded) resets: the MuJoCo
    states, the envs' generators and the episode counters travel along, which `--resume` relies on."""
    env = make_vec_env("walker3x2", 3, seed=4, options={"max_episode_steps": 15})
    rng = np.random.default_rng(0)
    env.reset()
    for _ in range(7):
        env.step(_random_actions(rng, env))
    copies = {"pickle": lambda e: pickle.loads(pickle.dumps(e)), "deepcopy": copy.deepcopy,
              "cloudpickle": lambda e: pickle.loads(cloudpickle.dumps(e))}
    clone = copies[copy_env](env)
    ends = 0
    for t in range(60):
        actions = _random_actions(rng, env)
        expected, got = env.step(actions), clone.step(actions)
        for part, a, b in zip(("obs", "rewards", "dones"), expected[:3], got[:3], strict=False):
            _assert_identical(a, b, f"step {t}, {part}")
        for e, (x, y) in enumerate(zip(expected[3], got[3], strict=True)):
            _assert_identical(x, y, f"step {t}, info of env {e}")
        ends += int(expected[2].sum())
    assert ends >= 6


def test_bad_actions_raise_one_line_and_step_nothing():
    env = vec_mamujoco_env("walker3x2", 3, agent_id=False)
    env.seed(0)
    env.reset()
    actions = np.zeros((3, 3, 2), np.float32)
    before = [raw.data.qpos.copy() for raw in env._raw]
    bad = actions.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"^env 1, agent_2: action contains NaN or inf"):
        env.step(bad)
    with pytest.raises(ValueError, match=r"shape \(3, 2\), expected \(3, 3, 2\)"):
        env.step(actions[0])
    with pytest.raises(ValueError, match="dtype bool, expected real numbers"):
        env.step(actions > 0)
    with pytest.raises(ValueError, match="are not an array"):
        env.step([[1.0], [1.0, 2.0]])
    assert all(np.array_equal(b, raw.data.qpos) for b, raw in zip(before, env._raw, strict=True))
    env.step(np.zeros((3, 3, 2)))  # float64 and int actions are fine, as in ArrayEnv
    env.step(np.zeros((3, 3, 2), np.int64))
    with pytest.raises(ValueError, match="before reset"):
        vec_mamujoco_env("walker3x2", 1, agent_id=False).step(actions[:1])


def test_nan_in_the_simulation_is_an_env_output_error():
    env = vec_mamujoco_env("halfcheetah2x3", 2, agent_id=False)
    env.reset()
    raw = env._raw[1]
    real_step = raw.step

    def step(action):  # MuJoCo resets a simulation that blows up: make the data NaN after the step
        out = real_step(action)
        raw.data.qvel[0] = np.nan  # the agents observe qvel
        return out

    raw.step = step
    with pytest.raises(envs.EnvOutputError, match=r"env 'halfcheetah2x3' \(copy 1\), step 1, agent 'agent_\d': "
                                                 "observation contains NaN or inf"):
        env.step(np.zeros((2, 2, 3), np.float32))


def test_info_arrays_are_copies():
    """An info value that views the simulation is copied, as DummyVecEnv's deepcopy of the infos does."""
    env = vec_mamujoco_env("halfcheetah2x3", 2, agent_id=False, max_episode_steps=2)
    env.reset()
    raw = env._raw[0]
    real_step = raw.step
    raw.step = lambda action: (*real_step(action)[:4], {"qpos": raw.data.qpos})
    for _ in range(2):  # the second step ends the episodes
        _, _, dones, infos = env.step(np.zeros((2, 2, 3), np.float32))
        assert not np.shares_memory(infos[0]["qpos"], raw.data.qpos)
    assert dones.all()


def test_sb3_vec_env_api():
    env = make_vec_env("ant4x2", 4, seed=0)  # MaMuJoCo: the vectorised env by default
    assert isinstance(env, VecMaMuJoCoEnv) and env.num_envs == 4
    reference = ArrayEnv(mamujoco_env("ant4x2", agent_id=False))
    assert env.observation_space == reference.observation_space
    assert env.action_space == reference.action_space
    obs = env.reset()
    assert all(obs[key].shape == (4, *space.shape) for key, space in env.observation_space.spaces.items())
    assert all(env.observation_space[key].contains(obs[key][0]) for key in obs)
    env.step_async(_random_actions(np.random.default_rng(0), env))
    obs, rewards, dones, infos = env.step_wait()
    assert rewards.shape == (4,) and rewards.dtype == np.float32 and dones.dtype == bool and len(infos) == 4
    assert env.get_attr("render_mode") == [None] * 4 and env.get_attr("name", [1]) == ["ant4x2"]
    assert env.env_is_wrapped(object) == [False] * 4 and set(env.reset_infos[0]) == {
        "x_position", "y_position", "distance_from_origin"}
    assert env_snapshot(env) is env
    env.close()
    assert isinstance(make_vec_env("ant4x2", 2, seed=0, kind="dummy"), DummyVecEnv)
    assert isinstance(make_vec_env("mamujoco:Hopper-3x1", 2, seed=0, kind="numpy"), VecMaMuJoCoEnv)
    with pytest.raises(ConfigError, match="--vec-env numpy needs a MaMuJoCo scenario"):
        make_vec_env("3m", 2, seed=0, kind="numpy")
    with pytest.raises(ValueError, match="distinct envs"):
        single = mamujoco_env("ant4x2")
        VecMaMuJoCoEnv([single, single])
    with pytest.raises(ValueError, match="copies of one scenario"):
        VecMaMuJoCoEnv([mamujoco_env("ant4x2"), mamujoco_env("walker3x2")])


def test_auto_vectorises_only_plain_mamujoco_envs(monkeypatch):
    """A MaMuJoCo name registered to another factory, or an env with a method replaced on the
    instance, is stepped by DummyVecEnv: the twin would bypass what was changed."""
    def patched(**kwargs):
        env = mamujoco_env("walker3x2", **kwargs)
        env.step = env.step
        return env

    monkeypatch.setitem(envs._REGISTRY, "walker3x2", patched)
    assert isinstance(make_vec_env("walker3x2", 2, seed=0), DummyVecEnv)
    with pytest.raises(ConfigError, match="--vec-env numpy needs a MaMuJoCo scenario"):
        make_vec_env("walker3x2", 2, seed=0, kind="numpy")


TIMING = {"charts/SPS", "time/rollout_s", "time/update_s"}


def test_mappo_is_the_same_on_either_vec_env_and_resumes_exactly(tmp_path):
    """MAPPO on walker3x2 (episodes end by falling): the vectorised env gives the very logs and weights
    DummyVecEnv gives; its checkpoint holds it (envs.pkl), and a run resumed from it equals a straight one."""
    new = mappo.main(quick_args(mappo, tmp_path, "walker3x2", "auto", total_timesteps=400))
    dummy = mappo.main(quick_args(mappo, tmp_path, "walker3x2", "dummy", total_timesteps=400, vec_env="dummy"))
    half = mappo.main(quick_args(mappo, tmp_path, "walker3x2", "half", total_timesteps=200))
    assert isinstance(load_checkpoint(half, env_state=True)[2]["envs"], VecMaMuJoCoEnv)
    resumed = mappo.main(replace(quick_args(mappo, tmp_path, "walker3x2", "x", total_timesteps=400), resume=str(half)))

    new_rows, dummy_rows = read_csv(new), read_csv(dummy)
    assert len(new_rows) == 2 and new_rows[-1]["charts/episodic_return"] != ""  # episodes ended
    for a, b in zip(new_rows, dummy_rows, strict=True):
        assert {k: v for k, v in a.items() if k not in TIMING} == {k: v for k, v in b.items() if k not in TIMING}
    a = load_checkpoint(new)[0]
    for other in (dummy, resumed):
        b = load_checkpoint(other)[0]
        assert b["global_step"] == 400 and a["value_norm"] == b["value_norm"]
        for part in ("actor", "critic"):
            for key, value in a[part].items():
                assert torch.equal(value, b[part][key]), (other.name, part, key)
