"""ArrayEnv: spaces, dead agents, masks, episode ends, env checkers, SB3 vec envs, bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from pettingzoo import ParallelEnv
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from envs import ArrayEnv, EnvOutputError, without_state
from envs.mamujoco import mamujoco_env

# TinyEnv's agents get rewards 1, 2 and 3: the warning about it is tested once, below.
pytestmark = pytest.mark.filterwarnings("ignore:env .* gives its agents different rewards")


class TinyEnv(ParallelEnv):
    """Three agents with unequal obs/action sizes; agent "c" dies at `die_at`, the rest truncate at `limit`.

    Rewards are 1, 2, 3 for a, b, c. With `masked`, a may not take action 3 and b not action 0
    (masks in infos); c never gets a mask. `all_die_at` terminates everyone at that step.
    """

    metadata = {"name": "tiny", "render_modes": ["rgb_array"], "render_fps": 4}
    possible_agents = ["a", "b", "c"]

    def __init__(self, continuous=False, masked=True, limit=6, die_at=3, all_die_at=None, with_state=True):
        self.continuous, self.masked, self.limit = continuous, masked, limit
        self.die_at, self.all_die_at = die_at, all_die_at
        self.render_mode = "rgb_array"
        self.agents = []
        shapes = [(2,), (3,), (2, 2)]
        self._obs_spaces = {a: spaces.Box(-10, 10, shape, np.float32) for a, shape in zip("abc", shapes, strict=True)}
        if continuous:
            self._act_spaces = {"a": spaces.Box(-2, 2, (2,), np.float32), "b": spaces.Box(-1, 1, (1,), np.float32),
                                "c": spaces.Box(0, 1, (2,), np.float32)}
        else:
            self._act_spaces = {"a": spaces.Discrete(4), "b": spaces.Discrete(4), "c": spaces.Discrete(3)}
        if with_state:
            self.state_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self._rng = np.random.default_rng()
        self.received: list[dict] = []

    def observation_space(self, agent):
        return self._obs_spaces[agent]

    def action_space(self, agent):
        return self._act_spaces[agent]

    def _obs(self):
        return {a: self._rng.uniform(-1, 1, self._obs_spaces[a].shape).astype(np.float32) for a in self.agents}

    def _infos(self):
        infos = {a: {"t": self.t} for a in self.agents}
        if self.masked and not self.continuous:
            infos.get("a", {})["action_mask"] = np.array([1, 1, 1, 0], dtype=np.int8)
            infos.get("b", {})["action_mask"] = np.array([0, 1, 1, 1], dtype=np.int8)
        return infos

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents, self.t = list(self.possible_agents), 0
        return self._obs(), self._infos()

    def step(self, actions):
        assert set(actions) == set(self.agents), f"actions for {set(actions)}, live {self.agents}"
        self.received.append(actions)
        self.t += 1
        agents = self.agents
        obs, infos = self._obs(), self._infos()
        rewards = {a: float("abc".index(a) + 1) for a in agents}
        everyone_dies = self.t == self.all_die_at
        terminations = {a: everyone_dies or (a == "c" and self.t == self.die_at) for a in agents}
        truncations = dict.fromkeys(agents, self.t >= self.limit and not everyone_dies)
        if everyone_dies or self.t >= self.limit:
            for info in infos.values():
                info["battle_won"] = everyone_dies
        self.agents = [a for a in agents if not terminations[a] and not truncations[a]]
        return obs, rewards, terminations, truncations, infos

    def state(self):
        return np.array([self.t, len(self.agents)], dtype=np.float32)

    def render(self):
        return np.zeros((4, 4, 3), dtype=np.uint8)


def test_spaces_discrete():
    env = ArrayEnv(TinyEnv())
    assert env.n_agents == 3 and env.agents == ["a", "b", "c"] and env.discrete
    space = env.observation_space
    assert space["obs"].shape == (3, 4) and space["state"].shape == (2,)
    assert space["alive"].shape == (3,) and space["action_mask"].shape == (3, 4)
    assert env.action_space == spaces.MultiDiscrete([4, 4, 4])


class StatelessTinyEnv(TinyEnv):
    state = ParallelEnv.state  # the base one, which raises NotImplementedError


def test_state_without_state_space_is_measured():
    env = ArrayEnv(TinyEnv(with_state=False))
    assert env.observation_space["state"].shape == (2,)


def test_spaces_continuous_and_state_fallback():
    env = ArrayEnv(StatelessTinyEnv(continuous=True))
    assert not env.discrete and "action_mask" not in env.observation_space.spaces
    assert env.action_space.shape == (3, 2)
    np.testing.assert_array_equal(env.action_space.low, [[-2, -2], [-1, -1], [0, 0]])
    np.testing.assert_array_equal(env.action_space.high, [[2, 2], [1, 1], [1, 1]])
    obs, _ = env.reset(seed=0)
    assert obs["state"].shape == (12,)
    np.testing.assert_array_equal(obs["state"], obs["obs"].ravel())


def test_observations_masks_dead_agents_and_rewards():
    tiny = TinyEnv()
    env = ArrayEnv(tiny)
    obs, info = env.reset(seed=0)
    assert info == {"t": 0}
    np.testing.assert_array_equal(obs["alive"], [1, 1, 1])
    np.testing.assert_array_equal(obs["action_mask"], [[1, 1, 1, 0], [0, 1, 1, 1], [1, 1, 1, 0]])
    assert not obs["obs"][0, 2:].any() and not obs["obs"][1, 3:].any()  # zero padding

    rewards = []
    for t in range(1, 7):
        obs, reward, terminated, truncated, info = env.step(np.array([0, 1, 2]) if t < 3 else np.array([2, 3, 0]))
        rewards.append(reward)
        if t == 3:  # c died this step: its final observation is still there, but it no longer acts
            np.testing.assert_array_equal(obs["alive"], [1, 1, 0])
            assert obs["obs"][2].any()
            np.testing.assert_array_equal(obs["action_mask"][2], [1, 0, 0, 0])
        if t > 3:  # c is dead: zero obs, only the no-op, and its action is not passed on
            assert not obs["obs"][2].any() and obs["alive"][2] == 0
            assert "c" not in tiny.received[-1]
        assert terminated is False and truncated is (t == 6)
    assert rewards == [2.0, 2.0, 2.0, 1.5, 1.5, 1.5]
    assert info["episode"] == {"r": pytest.approx(sum(rewards)), "l": 6}
    assert info["battle_won"] is False and info["t"] == 6
    np.testing.assert_array_equal(obs["state"], [5, 2])  # the env is not asked after the end: its last state


def test_all_dead_is_termination_with_battle_won():
    env = ArrayEnv(TinyEnv(all_die_at=2))
    env.reset(seed=0)
    assert env.step(np.zeros(3, dtype=int) + 1)[2:4] == (False, False)
    _, _, terminated, truncated, info = env.step(np.array([1, 1, 1]))
    assert terminated and not truncated and info["battle_won"] is True and info["episode"]["l"] == 2


def test_continuous_actions_are_cut_to_each_agent():
    tiny = TinyEnv(continuous=True)
    env = ArrayEnv(tiny)
    env.reset(seed=0)
    env.step(np.array([[0.5, -0.5], [0.25, np.nan], [1.0, 0.0]], dtype=np.float32))  # padded dim is ignored
    sent = tiny.received[-1]
    np.testing.assert_array_equal(sent["b"], [0.25])
    assert sent["a"].shape == (2,) and sent["a"].dtype == np.float32


@pytest.mark.parametrize("continuous", [False, True])
def test_env_checkers(continuous):
    # The checkers' random actions ignore masks: check with an env where every action is legal.
    tiny = TinyEnv(continuous=continuous, masked=False)
    if not continuous:
        tiny._act_spaces["c"] = spaces.Discrete(4)
    env = ArrayEnv(tiny)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)
        sb3_check_env(env)


def test_env_checkers_on_mamujoco():
    env = ArrayEnv(mamujoco_env("walker3x2"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)
        sb3_check_env(env)
    obs, _ = env.reset(seed=0)
    raw_obs, _ = mamujoco_env("walker3x2").reset(seed=0)
    np.testing.assert_array_equal(obs["obs"][1, :15], raw_obs["agent_1"].astype(np.float32))
    assert obs["state"].shape == (17,)


def test_determinism_by_seed():
    def rollout(seed):
        env = ArrayEnv(TinyEnv())
        out = [env.reset(seed=seed)[0]["obs"]]
        out += [env.step(np.array([1, 1, 1]))[0]["obs"] for _ in range(4)]
        return np.stack(out)

    np.testing.assert_array_equal(rollout(5), rollout(5))
    assert not np.array_equal(rollout(5), rollout(6))


def _make_tiny():
    return ArrayEnv(TinyEnv(limit=4))


@pytest.mark.parametrize("vec_env_cls", [DummyVecEnv, SubprocVecEnv])
def test_sb3_vec_envs(vec_env_cls):
    venv = vec_env_cls([_make_tiny, _make_tiny])
    try:
        obs = venv.reset()
        assert obs["obs"].shape == (2, 3, 4) and obs["action_mask"].shape == (2, 3, 4)
        for _ in range(1, 5):
            obs, rewards, dones, infos = venv.step(np.array([[1, 1, 1], [2, 2, 0]]))
        assert dones.all()  # truncated at the limit, then auto-reset
        for info in infos:
            assert info["TimeLimit.truncated"] is True
            assert info["episode"]["l"] == 4
            terminal = info["terminal_observation"]
            np.testing.assert_array_equal(terminal["alive"], [1, 1, 0])
            assert not terminal["obs"][2].any()
        np.testing.assert_array_equal(obs["alive"], np.ones((2, 3)))  # the reset observation
        np.testing.assert_array_equal(venv.env_method("render")[0], np.zeros((4, 4, 3)))
    finally:
        venv.close()


def test_vec_env_termination_is_not_truncation():
    venv = DummyVecEnv([lambda: ArrayEnv(TinyEnv(all_die_at=1))])
    venv.reset()
    _, _, dones, infos = venv.step(np.array([[1, 1, 1]]))
    assert dones[0] and infos[0]["TimeLimit.truncated"] is False


def test_render_forwards():
    assert ArrayEnv(TinyEnv()).render().shape == (4, 4, 3)


@pytest.mark.parametrize(
    "action, message",
    [
        (np.array([1, 1]), r"action has shape \(2,\)"),
        (np.array([[1, 1, 1]]), r"action has shape \(1, 3\)"),
        (np.array([3, 1, 1]), "a: action 3 is not allowed by its action mask"),
        (np.array([1, 0, 1]), "b: action 0 is not allowed"),
        (np.array([1, 1, 3]), "c: action 3 is not allowed"),  # beyond c's own Discrete(3)
        (np.array([1, 1, -1]), "c: action -1 is not allowed"),
        (np.array([1.5, 1, 1]), "a: action 1.5 is not an integer"),
        (np.array([1, np.nan, 1]), "b: action nan is not an integer"),
    ],
)
def test_bad_discrete_actions(action, message):
    env = ArrayEnv(TinyEnv())
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


@pytest.mark.parametrize(
    "action, message",
    [
        (np.zeros((3, 1)), r"action has shape \(3, 1\)"),
        (np.zeros(6), r"action has shape \(6,\)"),
        (np.array([[0, 0], [np.inf, 0], [0, 0]]), "b: action contains NaN or inf"),
        (np.array([[0, np.nan], [0, 0], [0, 0]]), "a: action contains NaN or inf"),
    ],
)
def test_bad_continuous_actions(action, message):
    env = ArrayEnv(TinyEnv(continuous=True))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_mixed_action_spaces_rejected():
    tiny = TinyEnv()
    tiny._act_spaces["c"] = spaces.Box(-1, 1, (2,))
    with pytest.raises(ValueError, match="Discrete or all"):
        ArrayEnv(tiny)


def test_combat_env_runs_with_masks():
    combat = pytest.importorskip("envs.combat")
    env = ArrayEnv(combat.combat_env("3m"))
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(200):
        action = np.array([rng.choice(np.flatnonzero(m)) for m in obs["action_mask"]])
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            assert "episode" in info and "battle_won" in info
            obs, _ = env.reset()


def _masked_out_actions(obs: dict) -> np.ndarray:
    """For every agent the first action its mask rules out."""
    return np.array([int(np.flatnonzero(m == 0)[0]) for m in obs["action_mask"]])


def test_masked_actions_pass_through_to_an_env_that_replaces_them():
    from envs import make_env
    from envs.combat import MAPS

    noop, stop = ArrayEnv(make_env("3m", illegal_action="noop")), ArrayEnv(make_env("3m", illegal_action="noop"))
    obs, _ = noop.reset(seed=0)
    stop.reset(seed=0)
    masked = _masked_out_actions(obs)  # no-op (0) for every live agent at the start
    assert all(obs["action_mask"][i, a] == 0 for i, a in enumerate(masked))
    for _ in range(3):  # the env replaces them by stop (1)
        got, expected = noop.step(masked)[0], stop.step(np.ones(3, np.int64))[0]
        for key in got:
            np.testing.assert_array_equal(got[key], expected[key])
    with pytest.raises(ValueError, match="agent_1: action 9 is not allowed"):
        noop.step(np.array([1, 9, 1]))  # out of range is still wrong input
    with pytest.raises(ValueError, match="agent_0: action 1.5 is not an integer"):
        noop.step(np.array([1.5, 1, 1]))

    strict = ArrayEnv(make_env("3m"))  # the default still raises
    obs, _ = strict.reset(seed=0)
    with pytest.raises(ValueError, match="agent_0: action 0 is not allowed by its action mask"):
        strict.step(_masked_out_actions(obs))

    for name in MAPS:
        env = ArrayEnv(make_env(name, illegal_action="noop"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            check_env(env)
            sb3_check_env(env)


class OddTinyEnv(TinyEnv):
    """Legal but unusual entries: a's obs as a (2, 1) array, b's as a list; a's mask shorter than
    4, b without a mask, c's mask as a list."""

    def _obs(self):
        obs = super()._obs()
        if "a" in obs:
            obs["a"] = obs["a"].reshape(2, 1)
        if "b" in obs:
            obs["b"] = obs["b"].tolist()
        return obs

    def _infos(self):
        infos = {a: {"t": self.t} for a in self.agents}
        infos.get("a", {})["action_mask"] = np.array([1, 1], dtype=np.int8)
        infos.get("c", {})["action_mask"] = [0, 1, 1]
        return infos


def test_odd_observations_and_masks():
    tiny = OddTinyEnv()
    env = ArrayEnv(tiny)
    obs, _ = env.reset(seed=0)
    tiny_obs = OddTinyEnv().reset(seed=0)[0]  # the same draws
    np.testing.assert_array_equal(obs["obs"][0], [*np.ravel(tiny_obs["a"]), 0, 0])
    np.testing.assert_array_equal(obs["obs"][1], np.array([*tiny_obs["b"], 0], dtype=np.float32))
    np.testing.assert_array_equal(obs["obs"][2], np.ravel(tiny_obs["c"]))
    np.testing.assert_array_equal(obs["action_mask"], [[1, 1, 0, 0], [1, 1, 1, 1], [0, 1, 1, 0]])
    assert obs["obs"].dtype == obs["action_mask"].dtype == np.float32
    with pytest.raises(ValueError, match="a: action 2 is not allowed"):
        env.step(np.array([2, 3, 1]))
    obs, *_ = env.step(np.array([1, 3, 2]))
    assert tiny.received[-1] == {"a": 1, "b": 3, "c": 2}


@pytest.mark.parametrize("dtype", [np.int64, np.int32, np.uint8, np.float32, np.float64, bool, "list"])
def test_discrete_actions_of_any_number_type_are_passed_as_ints(dtype):
    tiny = TinyEnv(masked=False)
    env = ArrayEnv(tiny)
    env.reset(seed=0)
    action = [1, 1, 0] if dtype is bool else [1, 3, 2]
    env.step(action if dtype == "list" else np.array(action, dtype=dtype))
    sent = tiny.received[-1]
    assert sent == dict(zip("abc", action, strict=True)) and all(type(a) is int for a in sent.values())


def test_returned_arrays_are_fresh_each_step():
    env = ArrayEnv(TinyEnv(limit=10))
    held = [env.reset(seed=0)[0]]
    for _ in range(5):
        held.append(env.step(np.array([1, 1, 1]))[0])
    snapshot = [{k: v.copy() for k, v in obs.items()} for obs in held]
    held[-1]["action_mask"][:] = 0  # a caller's edit changes none of the earlier arrays
    for before, after in zip(held[:-1], held[1:], strict=True):
        for key in before:
            assert not np.shares_memory(before[key], after[key]), key
    for obs, copy in zip(held[:-1], snapshot[:-1], strict=True):
        for key in obs:
            np.testing.assert_array_equal(obs[key], copy[key])


ENV_METHODS = ("reset", "step", "state", "render", "close", "observation_space", "action_space")


class EndingTinyEnv(TinyEnv):
    """TinyEnv that logs its method calls and whose state() raises once every agent is done, as
    multiwalker's does (its walkers are gone then)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.calls: list[str] = []

    def __getattribute__(self, name):
        if name in ENV_METHODS:
            object.__getattribute__(self, "calls").append(name)
        return object.__getattribute__(self, name)

    def state(self):
        if self.t and not self.agents:
            raise AttributeError("'NoneType' object has no attribute 'position'")
        return super().state()


@pytest.mark.parametrize("ending, last_state", [(dict(all_die_at=2), [1, 3]), (dict(limit=4), [3, 2])])
def test_nothing_but_reset_is_asked_after_the_episode_end(ending, last_state):
    tiny = EndingTinyEnv(**ending)
    venv = DummyVecEnv([lambda: ArrayEnv(tiny)])
    venv.reset()
    for _ in range(3):  # episodes, auto-reset by the vec env
        tiny.calls.clear()
        while True:
            _, _, dones, infos = venv.step(np.array([[1, 1, 1]]))
            if dones[0]:
                break
        ending_step = len(tiny.calls) - 1 - tiny.calls[::-1].index("step")
        assert tiny.calls[ending_step:] == ["step", "reset", "state"]  # the next episode's first state
        # The terminal state is the last one the env gave, from before the ending step.
        np.testing.assert_array_equal(infos[0]["terminal_observation"]["state"], last_state)
        assert infos[0]["terminal_observation"]["alive"].any() == ("limit" in ending)


def test_an_env_whose_state_stays_valid_gives_the_terminal_state():
    tiny = TinyEnv(limit=4)
    tiny.state_after_episode_end = True
    env = ArrayEnv(tiny)
    env.reset(seed=0)
    for _ in range(4):
        obs, _, _, truncated, _ = env.step(np.array([1, 1, 1]))
    assert truncated
    np.testing.assert_array_equal(obs["state"], [4, 0])


def test_images_are_refused_with_what_to_do():
    tiny = TinyEnv()
    tiny._obs_spaces["b"] = spaces.Box(0, 255, (8, 8, 3), np.uint8)
    with pytest.raises(EnvOutputError, match=r"agent 'b' observes images of shape \(8, 8, 3\) \(192 inputs\).*"
                                             r"supersuit.color_reduction_v0.*flatten_v0") as caught:
        ArrayEnv(tiny, name="pixels")
    assert "\n" not in str(caught.value) and "without_state" not in str(caught.value)

    tiny = TinyEnv()
    tiny.state_space = spaces.Box(0, 255, (4, 4, 3), np.uint8)
    with pytest.raises(EnvOutputError, match=r"state\(\) is an image of shape \(4, 4, 3\).*without_state"):
        ArrayEnv(tiny)
    env = ArrayEnv(without_state(tiny))  # the critic then sees the observations
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["state"], obs["obs"].ravel())
    assert env.step(np.array([1, 1, 1]))[0]["state"].shape == (12,)

    tiny = TinyEnv()  # feature grids of floats, as pursuit's 7x7x3, are no images
    tiny._obs_spaces["b"] = spaces.Box(0.0, 30.0, (7, 7, 3), np.float32)
    assert ArrayEnv(tiny).obs_dim == 147


class JoiningTinyEnv(TinyEnv):
    """TinyEnv where `joiner` observes at step 2 (the env expects no action from it); it is missing at
    reset unless `at_reset`. "stranger" is an agent outside possible_agents."""

    def __init__(self, joiner="c", at_reset=False, **kwargs):
        super().__init__(**kwargs)
        self.joiner, self.at_reset = joiner, at_reset
        self._obs_spaces["stranger"] = self._obs_spaces["a"]

    def reset(self, seed=None, options=None):
        obs, infos = super().reset(seed, options)
        if not self.at_reset and self.joiner in obs:
            self.agents.remove(self.joiner)
            del obs[self.joiner], infos[self.joiner]
        return obs, infos

    def step(self, actions):
        obs, rewards, terminations, truncations, infos = super().step(actions)
        if self.t == 2:
            obs[self.joiner] = np.zeros(self._obs_spaces[self.joiner].shape, np.float32)
            rewards[self.joiner] = 0.0
            terminations[self.joiner] = truncations[self.joiner] = False
        return obs, rewards, terminations, truncations, infos


@pytest.mark.parametrize("joiner, problem", [("c", r"joined after reset\(\)"),
                                             ("stranger", "is not in possible_agents")])
def test_agents_that_join_mid_episode_are_refused(joiner, problem):
    env = ArrayEnv(JoiningTinyEnv(joiner, die_at=None), name="joining")
    env.reset(seed=0)
    env.step(np.array([1, 1, 0]))
    with pytest.raises(EnvOutputError, match=f"env 'joining', step 2, agent '{joiner}': {problem}; .*possible_agents"):
        env.step(np.array([1, 1, 0]))


def test_a_stranger_at_reset_is_refused():
    class StrangerAtReset(TinyEnv):
        def reset(self, seed=None, options=None):
            obs, infos = super().reset(seed, options)
            return {**obs, "stranger": obs["a"]}, infos

    with pytest.raises(EnvOutputError, match="env 'odd', reset, agent 'stranger': is not in possible_agents"):
        ArrayEnv(StrangerAtReset(), name="odd").reset(seed=0)


def test_an_agent_that_comes_back_stays_dead():
    tiny = JoiningTinyEnv("c", at_reset=True, die_at=1)  # c dies at step 1 and observes again at step 2
    env = ArrayEnv(tiny)
    env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(np.array([1, 1, 0]))
    np.testing.assert_array_equal(obs["alive"], [1, 1, 0])
    assert "c" not in tiny.received[-1]


def test_agents_with_different_rewards_warn_once():
    env = ArrayEnv(TinyEnv(limit=3), name="mixed")  # rewards 1, 2, 3
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="env 'mixed' gives its agents different rewards: .* their mean") as caught:
        for _ in range(5):
            if env.step(np.array([1, 1, 1]))[3]:
                env.reset()
    assert len([w for w in caught if "different rewards" in str(w.message)]) == 1

    class SameRewards(TinyEnv):
        def step(self, actions):
            obs, rewards, terminations, truncations, infos = super().step(actions)
            return obs, dict.fromkeys(rewards, 1.0), terminations, truncations, infos

    env = ArrayEnv(SameRewards(limit=3))
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(2):
            env.step(np.array([1, 1, 1]))


def test_the_built_in_envs_give_their_own_terminal_state():
    # walker3x2 falls within a few dozen random steps; its state() is valid after that last step.
    env = ArrayEnv(mamujoco_env("walker3x2"))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(1000):
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        if terminated or truncated:
            break
    assert terminated
    np.testing.assert_array_equal(obs["state"], env.env.state().astype(np.float32))
