"""`sb3_lorasa.policy`: the same actions and returns as `--eval-only`, batched == per env, masks."""

import re

import numpy as np
import pytest
import torch
from _scripts import load_script, quick_args
from _tolerance import sum_tolerance

from sb3_lorasa.checkpoints import load_actor
from sb3_lorasa.evaluation import evaluate
from sb3_lorasa.policy import load_policy
from sb3_lorasa.vec_envs import EnvSpec, make_array_env

mappo = load_script("mappo_lora")

ENVS = ["3m", "halfcheetah2x3"]


@pytest.fixture(scope="module", params=ENVS)
def lora_run(request, tmp_path_factory):
    """A tiny MAPPO run that switches to rank-4 adapters halfway, so the adapters are non-zero."""
    runs = tmp_path_factory.mktemp("runs")
    return mappo.main(quick_args(mappo, runs, request.param, "lora", rank=4, switch_step=400))


class Recording:
    """Wraps an `ArrayEnv` and records the actions it is given."""

    def __init__(self, env):
        self.env, self.actions = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step(self, action):
        self.actions.append(np.array(action))
        return self.env.step(action)


def play(policy, env, episodes: int, seed: int) -> tuple[list[np.ndarray], list[float]]:
    """`predict` episodes seeded as `evaluate` seeds them: (actions, episodic returns)."""
    actions, returns = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        state, start, done = None, True, False
        while not done:
            action, state = policy.predict(obs, state, episode_start=start)
            actions.append(action)
            obs, _, terminated, truncated, info = env.step(action)
            done, start = terminated or truncated, False
        returns.append(info["episode"]["r"])
    return actions, returns


def test_same_actions_and_returns_as_eval_only(lora_run, capsys):
    policy = load_policy(lora_run)
    env_id = policy.env_id
    assert env_id in ENVS and policy.global_step == 800
    env = make_array_env(env_id)
    assert policy.n_agents == env.n_agents
    assert policy.observation_space == env.observation_space and policy.action_space == env.action_space

    actor, _ = load_actor(lora_run)
    recording = Recording(make_array_env(env_id))
    expected = evaluate(actor, recording, EnvSpec.of(env), episodes=2, seed=5)
    actions, returns = play(policy, env, episodes=2, seed=5)
    assert len(actions) == len(recording.actions)
    for ours, theirs in zip(actions, recording.actions, strict=True):
        np.testing.assert_array_equal(ours, theirs)
    assert np.mean(returns) == expected["episodic_return"]

    # The script itself: --eval-only seeds its episodes with --seed + 10000.
    args = mappo.Args(eval_only=True, checkpoint=str(lora_run), eval_episodes=2)
    mappo.main(args)
    printed = float(re.search(r"episodic_return (-?[\d.]+)", capsys.readouterr().out).group(1))
    _, returns = play(policy, env, episodes=2, seed=args.seed + 10_000)
    assert abs(float(np.mean(returns)) - printed) <= 5e-4 + 1e-9  # printed with 3 decimals


def test_batched_equals_per_env_loop(lora_run):
    policy = load_policy(lora_run)
    n_envs = 3
    envs = [policy.make_env() for _ in range(n_envs)]
    obs = [env.reset(seed=10 + e)[0] for e, env in enumerate(envs)]
    states = [policy.initial_state() for _ in envs]
    batch_state = policy.initial_state(n_envs)
    starts = np.ones(n_envs, bool)
    # A batch of 3 and a batch of 1 may add in other orders: a step's output adds about obs_dim + 4 x hidden
    # float32 terms of size below 1 (fc1, the GRU's projections, the head), and the hidden state carries
    # rounding over the 12 steps. Discrete actions (3m) must then be equal.
    tol = sum_tolerance(terms=12 * (policy.spec.obs_dim + 4 * policy.actor.hidden_size))
    for step in range(12):
        batch_obs = {key: np.stack([o[key] for o in obs]) for key in obs[0]}
        batch_actions, batch_state = policy.predict(batch_obs, batch_state, episode_start=starts)
        assert batch_actions.shape[:2] == (n_envs, policy.n_agents)
        assert batch_state.shape == (n_envs, policy.n_agents, policy.actor.hidden_size)
        for e, env in enumerate(envs):
            action, states[e] = policy.predict(obs[e], states[e], episode_start=starts[e])
            np.testing.assert_allclose(batch_actions[e], action, **tol)
            np.testing.assert_allclose(batch_state[e], states[e], **tol)
            obs[e], _, terminated, truncated, _ = env.step(action)
            starts[e] = terminated or truncated
            if starts[e]:
                obs[e], _ = env.reset()
        starts[0] = step == 5  # an episode start in the middle of a rollout resets only that env


def test_masks_are_respected():
    """Sampled and greedy actions stay within random masks, given directly or in the obs dict."""
    from sb3_lorasa.networks import RecurrentActor
    from sb3_lorasa.policy import LoRASAPolicy

    env = make_array_env("3m")
    spec = EnvSpec.of(env)
    actor = RecurrentActor(spec.obs_dim, spec.n_agents, spec.action_dim, True)
    policy = LoRASAPolicy(actor, "3m", 0, "cpu")
    rng = np.random.default_rng(0)
    n_envs = 64
    obs = rng.normal(size=(n_envs, spec.n_agents, spec.obs_dim)).astype(np.float32)
    masks = (rng.random((n_envs, spec.n_agents, spec.action_dim)) < 0.3).astype(np.float32)
    masks[..., 1] = 0.0
    masks[np.arange(n_envs), :, rng.integers(2, spec.action_dim, n_envs)] = 1.0  # at least one legal
    torch.manual_seed(0)
    for deterministic in (True, False):
        for _ in range(5):
            actions, _ = policy.predict(obs, action_masks=masks, deterministic=deterministic)
            assert np.take_along_axis(masks, actions[..., None], -1).all()
            actions, _ = policy.predict({"obs": obs, "action_mask": masks}, deterministic=deterministic)
            assert np.take_along_axis(masks, actions[..., None], -1).all()
    single, _ = policy.predict(obs[0], action_masks=masks[0])
    assert single.shape == (spec.n_agents,) and masks[0][np.arange(spec.n_agents), single].all()


def test_bad_obs_shape_is_refused(lora_run):
    policy = load_policy(lora_run)
    with pytest.raises(ValueError, match="predict: obs must have shape"):
        policy.predict(np.zeros((policy.n_agents + 1, policy.spec.obs_dim)))
