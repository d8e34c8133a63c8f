"""The vectorised combat env (`envs.vec_combat.VecCombatEnv`) against its reference, SB3's
`DummyVecEnv` of `ArrayEnv(CombatEnv)`: the same trajectories for the same seeds and actions,
illegal input, pickling, the SB3 VecEnv API, and the training scripts on it (resume included)."""

import pickle
from dataclasses import replace

import cloudpickle
import numpy as np
import pytest
import torch
from _scripts import load_script, quick_args
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from envs import ArrayEnv
from envs.combat import combat_env
from envs.vec_combat import RESETS_PER_REFILL, VecCombatEnv, vec_combat_env
from sb3_lorasa.checkpoints import load_checkpoint
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.vec_envs import env_snapshot, make_vec_env

mappo = load_script("mappo_lora")


def _pair(n_envs: int, seed: int, **kwargs) -> tuple[VecEnv, VecEnv]:
    """(reference, vectorised) for combat_env(**kwargs), both seeded `seed + i`."""
    ref = DummyVecEnv([lambda: ArrayEnv(combat_env(**kwargs)) for _ in range(n_envs)])
    new = VecCombatEnv(combat_env(**kwargs), n_envs)
    ref.seed(seed)
    new.seed(seed)
    return ref, new


def _random_actions(rng: np.random.Generator, masks: np.ndarray, legal: bool = True) -> np.ndarray:
    """A uniform legal action per agent (or, with legal=False, any action at all)."""
    if not legal:
        return rng.integers(0, masks.shape[-1], masks.shape[:-1])
    return np.argmax(np.where(masks > 0, rng.random(masks.shape), -1.0), axis=-1)


def _assert_same_obs(a: dict, b: dict, where: str) -> None:
    assert a.keys() == b.keys(), where
    for key in a:
        assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), (where, key)


def _assert_same_infos(ref_infos: list[dict], new_infos: list[dict], where: str) -> None:
    for e, (x, y) in enumerate(zip(ref_infos, new_infos, strict=True)):
        x, y = dict(x), dict(y)
        x_final, y_final = x.pop("terminal_observation", None), y.pop("terminal_observation", None)
        assert x == y, (where, e, x, y)
        assert (x_final is None) == (y_final is None), (where, e)
        if x_final is not None:
            _assert_same_obs(x_final, y_final, f"{where}, env {e}, terminal observation")


def _run_both(ref: VecEnv, new: VecEnv, steps: int, seed: int, legal: bool = True) -> dict[str, int]:
    """Step both with the same random actions and check every output; count what happened."""
    rng = np.random.default_rng(seed)
    ref_obs, new_obs = ref.reset(), new.reset()
    _assert_same_obs(ref_obs, new_obs, "reset")
    seen = {"episodes": 0, "wins": 0, "time_limits": 0, "deaths": 0}
    for t in range(steps):
        actions = _random_actions(rng, ref_obs["action_mask"], legal)
        ref_obs, ref_rewards, ref_dones, ref_infos = ref.step(actions)
        new_obs, new_rewards, new_dones, new_infos = new.step(actions)
        where = f"step {t}"
        _assert_same_obs(ref_obs, new_obs, where)
        assert ref_rewards.dtype == new_rewards.dtype and np.array_equal(ref_rewards, new_rewards), where
        assert ref_dones.dtype == new_dones.dtype and np.array_equal(ref_dones, new_dones), where
        _assert_same_infos(ref_infos, new_infos, where)
        seen["episodes"] += int(ref_dones.sum())
        seen["wins"] += sum(bool(info.get("battle_won")) for info in ref_infos)
        seen["time_limits"] += sum(info["TimeLimit.truncated"] for info in ref_infos)
        seen["deaths"] += int(((new_obs["alive"] == 0) & ~new_dones[:, None]).sum())
    return seen


@pytest.mark.parametrize("map_name", ["3m", "2s3z", "MMM", "1c3s5z", "MMM2"])
def test_same_trajectories_as_array_env(map_name):
    """Medivacs (MMM, MMM2: healing, energy), the colossus (1c3s5z: splash), shields (2s3z), through
    wins, losses and auto-resets."""
    ref, new = _pair(3, seed=11, map_name=map_name)
    seen = _run_both(ref, new, steps=150, seed=5)
    assert seen["episodes"] >= 3 and seen["deaths"] > 0


def test_same_trajectories_through_time_limits_and_noise_refills():
    """Short episodes: truncations (TimeLimit.truncated, the final state for bootstrapping), and
    more resets per env than the noise pool holds, so it is refilled mid-run."""
    ref, new = _pair(2, seed=3, map_name="3m", episode_limit=3)
    seen = _run_both(ref, new, steps=3 * (RESETS_PER_REFILL + 8), seed=1)
    assert seen["time_limits"] > 2 * RESETS_PER_REFILL


def test_same_trajectories_with_noop_replacement():
    """illegal_action="noop": any action of a live agent is taken, masked-out ones become stop."""
    ref, new = _pair(3, seed=0, map_name="2s3z", illegal_action="noop")
    seen = _run_both(ref, new, steps=120, seed=2, legal=False)
    assert seen["episodes"] >= 1


@pytest.mark.parametrize("map_name, caps", [("3m", (8, 8)), ("2s3z", (8, 8)), ("MMM", (12, 12))])
def test_same_trajectories_with_padded_layout(map_name, caps):
    """max_allies / max_enemies (absent units padded in, their attack actions masked): shields and
    types (2s3z), medivacs (MMM), through wins, losses and auto-resets."""
    ref, new = _pair(3, seed=11, map_name=map_name, max_allies=caps[0], max_enemies=caps[1])
    assert new.observation_space == ref.observation_space and new.action_space == ref.action_space
    assert new.observation_space["obs"].shape[1] > ArrayEnv(combat_env(map_name)).observation_space["obs"].shape[1]
    seen = _run_both(ref, new, steps=150, seed=5)
    assert seen["episodes"] >= 3 and seen["deaths"] > 0


def test_seeding_follows_dummy_vec_env():
    """reset() after seed(s) restarts env i from seed s + i; a reset without seed() goes on with
    each env's generator, as CombatEnv does."""
    ref, new = _pair(2, seed=7, map_name="3m")
    assert new.seed(7) == ref.seed(7) == [7, 8]
    _assert_same_obs(ref.reset(), new.reset(), "seeded")
    _assert_same_obs(ref.reset(), new.reset(), "unseeded")
    first = vec_combat_env("3m", 2)
    first.seed(7)
    assert np.array_equal(first.reset()["obs"], _pair(2, seed=7, map_name="3m")[1].reset()["obs"])


def test_illegal_input_raises_one_line_and_steps_nothing():
    new = vec_combat_env("3m", 3)
    new.seed(0)
    obs = new.reset()
    actions = _random_actions(np.random.default_rng(0), obs["action_mask"])
    before = pickle.dumps(new._state)
    bad = actions.copy()
    bad[1, 2] = 6 + 2  # attack enemy 2, out of range at the start
    with pytest.raises(ValueError, match=r"^env 1, agent_2: action 8 is not allowed by its action mask$"):
        new.step(bad)
    bad = actions.copy()
    bad[2, 0] = 99
    with pytest.raises(ValueError, match="env 2, agent_0: action 99 is not allowed"):
        new.step(bad)
    with pytest.raises(ValueError, match=r"env 0, agent_1: action 1.5 is not an integer"):
        new.step(np.where(np.arange(3) == 1, 1.5, actions.astype(float)))
    with pytest.raises(ValueError, match=r"shape \(3,\), expected \(3, 3\)"):
        new.step(actions[0])
    with pytest.raises(ValueError, match="actions must be integers"):
        new.step(actions.astype(str))
    assert pickle.dumps(new._state) == before  # nothing was stepped
    new.step(actions.astype(float))  # integral floats are fine, as in ArrayEnv


def test_dead_agents_actions_are_ignored():
    ref, new = _pair(4, seed=2, map_name="3m")
    rng = np.random.default_rng(0)
    ref_obs, new_obs = ref.reset(), new.reset()
    n_dead = 0
    for _ in range(60):
        actions = _random_actions(rng, ref_obs["action_mask"])
        dead = ref_obs["alive"] == 0
        n_dead += int(dead.sum())
        garbage = np.where(dead, rng.integers(-5, 50, actions.shape), actions)  # ArrayEnv ignores them
        ref_obs, ref_rewards, _, _ = ref.step(actions)
        new_obs, new_rewards, _, _ = new.step(garbage)
        _assert_same_obs(ref_obs, new_obs, "garbage for dead agents")
        assert np.array_equal(ref_rewards, new_rewards)
    assert n_dead > 0


@pytest.mark.parametrize("dumps", [pickle.dumps, cloudpickle.dumps], ids=["pickle", "cloudpickle"])
def test_pickled_env_continues_exactly(dumps):
    """A copy taken mid-episode goes on as the original, through later resets (the generators and
    the noise pool travel along), which `--resume` relies on."""
    env = vec_combat_env("3m", 3, episode_limit=20)
    env.seed(4)
    obs = env.reset()
    rng = np.random.default_rng(0)
    for _ in range(17):
        obs, _, _, _ = env.step(_random_actions(rng, obs["action_mask"]))
    copy = pickle.loads(dumps(env))
    for t in range(80):  # several more episodes each
        actions = _random_actions(rng, obs["action_mask"])
        obs, rewards, dones, infos = env.step(actions)
        copy_obs, copy_rewards, copy_dones, copy_infos = copy.step(actions)
        _assert_same_obs(obs, copy_obs, f"step {t}")
        assert np.array_equal(rewards, copy_rewards) and np.array_equal(dones, copy_dones)
        _assert_same_infos(infos, copy_infos, f"step {t}")


def test_sb3_vec_env_api():
    env = make_vec_env("3m", 4, seed=0)  # combat maps: the vectorised env by default
    assert isinstance(env, VecCombatEnv) and env.num_envs == 4
    reference = ArrayEnv(combat_env("3m"))
    assert env.observation_space == reference.observation_space
    assert env.action_space == reference.action_space
    obs = env.reset()
    assert all(obs[key].shape == (4, *space.shape) for key, space in env.observation_space.spaces.items())
    assert all(env.observation_space[key].contains(obs[key][0]) for key in obs)
    env.step_async(_random_actions(np.random.default_rng(0), obs["action_mask"]))
    obs, rewards, dones, infos = env.step_wait()
    assert rewards.shape == (4,) and rewards.dtype == np.float32 and dones.dtype == bool and len(infos) == 4
    assert env.get_attr("render_mode") == [None] * 4 and env.get_attr("map_name", [1]) == ["3m"]
    assert env.env_is_wrapped(object) == [False] * 4 and env.reset_infos == [{}] * 4
    assert env_snapshot(env) is env
    env.close()
    assert isinstance(make_vec_env("3m", 2, seed=0, kind="dummy"), DummyVecEnv)
    with pytest.raises(ConfigError, match="--vec-env numba needs a combat map"):
        make_vec_env("walker3x2", 2, seed=0, kind="numba")
    with pytest.raises(ValueError, match="before reset"):
        vec_combat_env("3m", 1).step(np.ones((1, 3), np.int64))


def test_training_is_the_same_on_either_vec_env_and_resumes_exactly(tmp_path):
    """MAPPO on 3m: the vectorised env gives the very weights DummyVecEnv gives; its checkpoint holds
    it (envs.pkl), and a run resumed from it equals a straight one."""
    straight = mappo.main(quick_args(mappo, tmp_path, "3m", "straight", total_timesteps=400))
    dummy = mappo.main(quick_args(mappo, tmp_path, "3m", "dummy", total_timesteps=400, vec_env="dummy"))
    half = mappo.main(quick_args(mappo, tmp_path, "3m", "half", total_timesteps=200))
    assert isinstance(load_checkpoint(half, env_state=True)[2]["envs"], VecCombatEnv)
    resumed = mappo.main(replace(quick_args(mappo, tmp_path, "3m", "x", total_timesteps=400), resume=str(half)))
    a = load_checkpoint(straight)[0]
    for other in (dummy, resumed):
        b = load_checkpoint(other)[0]
        assert b["global_step"] == 400
        for part in ("actor", "critic"):
            for key, value in a[part].items():
                assert torch.equal(value, b[part][key]), (other.name, part, key)


def patched_combat_env():
    """A CombatEnv with `step` replaced on the instance: `auto` must not vectorise it."""
    env = combat_env("3m")
    env.step = env.step
    return env


def test_auto_vectorises_only_plain_combat_envs():
    assert isinstance(make_vec_env("test_vec_combat:patched_combat_env", 2, seed=0), DummyVecEnv)
    assert isinstance(make_vec_env("MMM", 2, seed=0), VecCombatEnv)
