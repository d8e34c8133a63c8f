"""MaMuJoCo scenarios: PettingZoo API, equality with gymnasium-robotics, seeding, bad input, interop."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest
from gymnasium_robotics.envs.multiagent_mujoco.mujoco_multi import MultiAgentMujocoEnv
from pettingzoo.test import parallel_api_test, parallel_seed_test

from envs import make_env
from envs.mamujoco import mamujoco_env, parse_name, walker3x2_factorization

NAMED = ["halfcheetah2x3", "ant4x2", "walker3x2", "humanoid9|8"]
# Pusher is left out: its two shoulder joints share a label in gymnasium-robotics, so the order of
# their observations depends on set iteration and differs between two gymnasium-robotics instances.
OTHERS = ["mamujoco:Hopper-3x1", "mamujoco:Swimmer-2x1", "mamujoco:Reacher-2x1", "mamujoco:Walker2d-2x3",
          "mamujoco:Ant-2x4d", "mamujoco:HumanoidStandup-9|8", "mamujoco:ManySegmentAnt-2x3"]


def reference(name: str, agent_obsk: int = 1) -> MultiAgentMujocoEnv:
    scenario, conf = parse_name(name)
    factorization = walker3x2_factorization() if name == "walker3x2" else None
    return MultiAgentMujocoEnv(scenario, conf, agent_obsk=agent_obsk, agent_factorization=factorization)


def random_actions(env, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32) for a in env.possible_agents}


@pytest.mark.parametrize(
    "name, agent_obsk",
    [(name, 1) for name in NAMED + OTHERS]
    + [("ant4x2", 0), ("humanoid9|8", 2), ("walker3x2", 2), ("halfcheetah2x3", 3)],
)
def test_observations_equal_gymnasium_robotics(name: str, agent_obsk: int) -> None:
    ours = mamujoco_env(name, agent_obsk=agent_obsk, agent_id=False, global_state_obs=False)
    ref = reference(name, agent_obsk)
    assert ours.possible_agents == ref.possible_agents
    rng = np.random.default_rng(0)
    obs, _ = ours.reset(seed=1)
    ref_obs, _ = ref.reset(seed=1)
    for t in range(150):
        for agent in ours.possible_agents:
            assert ours.observation_space(agent).shape == ref.observation_space(agent).shape
            np.testing.assert_array_equal(obs[agent], ref_obs[agent], err_msg=f"{name} {agent} step {t}")
        np.testing.assert_array_equal(ours.state(), ref.state())
        actions = random_actions(ours, rng)
        obs, rew, term, trunc, _ = ours.step(actions)
        ref_obs, ref_rew, ref_term, ref_trunc, _ = ref.step(actions)
        assert (rew, term, trunc) == (ref_rew, ref_term, ref_trunc)
        if not ours.agents:
            obs, _ = ours.reset(seed=t)
            ref_obs, _ = ref.reset(seed=t)


def test_walker_without_the_roots_observations_as_the_authors_build_them() -> None:
    """`global_categories=()` (benchmarks/paper_gap.py's authors-obs): gymnasium-robotics' observations
    without the root's 2 positions and 3 velocities, which every agent sees by default."""
    ours = mamujoco_env("walker3x2", agent_id=False, global_categories=())
    ref = MultiAgentMujocoEnv(*parse_name("walker3x2"), agent_obsk=1, agent_factorization=walker3x2_factorization(),
                              global_categories=())
    default = mamujoco_env("walker3x2", agent_id=False)
    obs, ref_obs, full = ours.reset(seed=3)[0], ref.reset(seed=3)[0], default.reset(seed=3)[0]
    rng = np.random.default_rng(0)
    for t in range(50):
        for agent in ours.possible_agents:
            np.testing.assert_array_equal(obs[agent], ref_obs[agent], err_msg=f"{agent} step {t}")
            assert len(full[agent]) - len(obs[agent]) == 5
            root = np.concatenate([default._env.data.qpos[1:3], default._env.data.qvel[:3]])
            np.testing.assert_array_equal(np.sort(full[agent]), np.sort(np.concatenate([obs[agent], root])))
        actions = random_actions(ours, rng)
        obs, ref_obs, full = (env.step(actions)[0] for env in (ours, ref, default))
        if not ours.agents:
            break


def test_walker_state_clips_qvel_but_local_obs_do_not() -> None:
    """The documented Walker2d difference: state() clips qvel to +-10, agents see the raw qvel."""
    env = mamujoco_env("walker3x2", agent_id=False)
    env.reset(seed=0)
    qvel = env._env.data.qvel
    qvel[3] = 50.0  # thigh_joint velocity, observed by agent_1
    obs = env._observe(env._env._get_obs())
    assert 50.0 in obs["agent_1"]
    assert env._env._get_obs()[8 + 3] == 10.0


def test_humanoid_observes_global_state_with_id() -> None:
    env = mamujoco_env("humanoid9x8")
    obs, _ = env.reset(seed=0)
    state = env.state()
    assert state.shape == (348,)
    for i, agent in enumerate(env.possible_agents):
        np.testing.assert_array_equal(obs[agent][:348], state)
        np.testing.assert_array_equal(obs[agent][348:], np.eye(2)[i])


def test_agent_id_and_padding() -> None:
    env = mamujoco_env("walker3x2", pad_obs=True)
    plain = mamujoco_env("walker3x2", agent_id=False)
    obs, _ = env.reset(seed=0)
    plain_obs, _ = plain.reset(seed=0)
    sizes = [plain.observation_space(a).shape[0] for a in plain.possible_agents]
    assert sizes == [10, 12, 11]
    for i, agent in enumerate(env.possible_agents):
        assert obs[agent].shape == (12 + 3,)
        np.testing.assert_array_equal(obs[agent][: sizes[i]], plain_obs[agent])
        assert not obs[agent][sizes[i] : 12].any()
        np.testing.assert_array_equal(obs[agent][12:], np.eye(3)[i])


@pytest.mark.parametrize("name", NAMED)
def test_parallel_api(name: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parallel_api_test(mamujoco_env(name), num_cycles=200)


@pytest.mark.parametrize("name", NAMED)
def test_parallel_seed(name: str) -> None:
    parallel_seed_test(lambda: mamujoco_env(name), num_cycles=100)


def test_time_limit_is_truncation_with_episode_stats() -> None:
    env = mamujoco_env("halfcheetah2x3", max_episode_steps=5)
    env.reset(seed=0)
    total = 0.0
    for _ in range(5):
        _, rew, term, trunc, infos = env.step({a: np.zeros(3) for a in env.possible_agents})
        total += rew["agent_0"]
    assert trunc == {"agent_0": True, "agent_1": True} and not any(term.values())
    assert env.agents == []
    assert infos["agent_0"]["episode"] == {"r": pytest.approx(total), "l": 5}
    with pytest.raises(ValueError, match="call reset"):
        env.step({a: np.zeros(3) for a in env.possible_agents})


def test_termination() -> None:
    env = mamujoco_env("humanoid9|8")
    env.reset(seed=0)
    for t in range(1000):  # noqa: B007 (t counts the steps, read after the loop)
        _, _, term, trunc, infos = env.step({a: np.full(env.action_space(a).shape, 0.4) for a in env.possible_agents})
        if not env.agents:
            break
    assert all(term.values()) and not any(trunc.values())
    assert infos["agent_1"]["episode"]["l"] == t + 1


def test_determinism_by_seed() -> None:
    def rollout(seed: int) -> list[np.ndarray]:
        env, rng = mamujoco_env("ant4x2"), np.random.default_rng(0)
        obs, _ = env.reset(seed=seed)
        out = [obs["agent_0"]]
        for _ in range(20):
            obs, *_ = env.step(random_actions(env, rng))
            out.append(obs["agent_3"])
        return out

    a, b, c = rollout(3), rollout(3), rollout(4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize("copy_env", ["pickle", "deepcopy"])
def test_a_copied_env_continues_exactly(copy_env: str) -> None:
    """What `--resume` relies on: a pickled env continues mid-episode, and later resets draw the same noise."""
    import copy
    import pickle

    import cloudpickle

    env, rng = mamujoco_env("walker3x2", max_episode_steps=15), np.random.default_rng(0)
    env.reset(seed=3)
    for _ in range(7):
        env.step(random_actions(env, rng))
    clone = pickle.loads(cloudpickle.dumps(env)) if copy_env == "pickle" else copy.deepcopy(env)
    for _ in range(3):  # the rest of this episode, then two more (unseeded resets)
        actions = random_actions(env, rng)
        while env.agents:
            got, expected = clone.step(actions), env.step(actions)
            for a, b in zip(got, expected, strict=True):
                np.testing.assert_equal(a, b)
            actions = random_actions(env, rng)
        np.testing.assert_equal(clone.reset(), env.reset())
        np.testing.assert_array_equal(clone.state(), env.state())


def test_registry() -> None:
    env = make_env("mamujoco:Hopper-3x1", agent_id=False)
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2"]
    assert make_env("humanoid9x8").observation_space("agent_0").shape == (350,)


@pytest.mark.parametrize("name", ["walker4x2", "mamujoco:Hopper-7x1", "mamujoco:Nope-2x1", "mamujoco:Hopper"])
def test_unknown_scenario(name: str) -> None:
    with pytest.raises(ValueError, match="unknown MaMuJoCo scenario"):
        mamujoco_env(name)


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"agent_0": np.zeros(3)}, "agent_1: no action"),
        ({"agent_0": np.zeros(4), "agent_1": np.zeros(2)}, "agent_0: action has shape"),
        ({"agent_0": np.zeros((3, 1)), "agent_1": np.zeros((3, 1))}, "agent_0: action has shape"),
        ({"agent_0": 0.0, "agent_1": np.zeros(3)}, "agent_0: action has shape"),
        ({"agent_0": np.zeros(3), "agent_1": np.array([0.0, np.nan, 0.0])}, "agent_1: action contains NaN"),
        ({"agent_0": np.array([np.inf, 0, 0]), "agent_1": np.zeros(3)}, "agent_0: action contains NaN or inf"),
        ({"agent_0": np.zeros(3), "agent_1": "abc"}, "agent_1: action 'abc' is not numeric"),
    ],
)
def test_bad_actions(bad: dict, message: str) -> None:
    env = mamujoco_env("halfcheetah2x3")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(bad)


def test_huge_finite_action_is_not_rejected() -> None:
    env = mamujoco_env("halfcheetah2x3")
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the dot product and the env's ctrl cost overflow
        env.step({"agent_0": np.array([1e200, 0, 0]), "agent_1": np.zeros(3)})


def test_render_rgb_array(monkeypatch) -> None:
    import os

    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))  # headless offscreen GL
    env = mamujoco_env("halfcheetah2x3", render_mode="rgb_array")
    env.reset(seed=0)
    try:
        frame = env.render()
    except Exception as err:  # no usable GL on this machine
        pytest.skip(f"no offscreen OpenGL: {err!r}")
    finally:
        env.close()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8


def test_supersuit_sb3_ppo() -> None:
    """The classic PettingZoo -> SuperSuit -> SB3 pipeline, with our own padding (no pad_observations_v0)."""
    import supersuit as ss
    from stable_baselines3 import PPO

    env = mamujoco_env("walker3x2", pad_obs=True)
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    venv = ss.concat_vec_envs_v1(venv, 2, num_cpus=0, base_class="stable_baselines3")
    assert venv.num_envs == 2 * 3
    # No PPO(seed=...): it calls venv.seed(), which SuperSuit's ConcatVecEnv lacks under SB3 >= 2.
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, device="cpu")
    model.learn(total_timesteps=2 * 3 * 32)
    venv.close()


NOTICE_PROBE = """
import importlib.metadata, sys, farama_notifications as farama
notices = farama.notifications.setdefault("gymnasium_robotics", {})
version = importlib.metadata.version("gymnasium-robotics")
if sys.argv[1] == "adroit" and not notices.get(version, "").startswith("AdroitHand"):
    sys.exit(3)  # this gymnasium-robotics prints no such notice
if sys.argv[1] == "other":
    notices[version] = "another notice"
import envs
envs.make_env("walker3x2")
"""


@pytest.mark.parametrize("notice", ["adroit", "other"])
def test_import_drops_only_gymnasium_robotics_adroit_notice(notice: str) -> None:
    done = subprocess.run([sys.executable, "-c", NOTICE_PROBE, notice], capture_output=True, text=True, timeout=120)
    if done.returncode == 3:
        pytest.skip("this gymnasium-robotics has no AdroitHand notice")
    assert done.returncode == 0, done.stderr
    assert "AdroitHand" not in done.stderr
    assert ("another notice" in done.stderr) == (notice == "other")
