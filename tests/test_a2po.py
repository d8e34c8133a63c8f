"""Tests of algos/a2po_lora.py: the A2PO pieces on hand-made arrays, one agent == MAPPO, smoke runs, resume."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from _scripts import last, load_script, quick_args, read_csv
from _tolerance import sum_tolerance
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer

from sb3_lorasa.buffer import MultiAgentRolloutBuffer
from sb3_lorasa.checkpoints import load_checkpoint
from sb3_lorasa.distributions import action_distribution
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.networks import RecurrentActor

a2po = load_script("a2po_lora")
mappo = load_script("mappo_lora")

MUJOCO, COMBAT, ONE_AGENT = "halfcheetah2x3", "3m", "test_a2po:one_marine"


def one_marine():
    """A one-agent combat env: A2PO on it must be exactly MAPPO."""
    from envs.combat import combat_env

    return combat_env(allies={"marine": 1}, enemies={"marine": 1}, episode_limit=30)


# ---- The A2PO pieces on hand-made arrays ---------------------------------------------------------
def test_clip_schedule():
    assert [a2po.agent_clip(0.2, k, 4) for k in range(1, 5)] == pytest.approx([0.125, 0.15, 0.175, 0.2])
    assert a2po.agent_clip(0.2, 1, 1) == 0.2  # one agent: PPO's clip, exactly


def test_preceding_correction_and_surrogate():
    log_ratios = np.log(np.array([[[1.5, 9.0, 0.8], [1.0, 0.5, 1.02]]]))  # (T=1, E=2, N=3)
    preceding = np.array([True, False, True])  # agent 1 is neither updated yet nor counted
    product = a2po.preceding_ratio(log_ratios, preceding)
    # These are float64 (np.log, a sum of 3 terms, np.exp): numpy's default rtol of 1e-7 is far above
    # their rounding; the float32 surrogate below is one multiply per factor, within torch's default.
    np.testing.assert_allclose(product, [[1.2, 1.02]])
    np.testing.assert_allclose(a2po.preceding_correction(product, 0.1), [[1.1, 1.02]])
    np.testing.assert_allclose(a2po.preceding_ratio(log_ratios, np.zeros(3, bool)), np.ones((1, 2)))

    ratio = torch.tensor([1.0, 1.3, 0.7, 1.0])
    advantages = torch.tensor([1.0, 1.0, -1.0, -2.0])
    correction = torch.tensor([1.1, 1.0, 1.0, 0.9])
    # r' = [1.1, 1.3, 0.7, 0.9]; clip 0.2 -> [1.1, 1.2, 0.8, 0.9]; min(r' A, clip(r') A)
    expected = torch.tensor([1.1, 1.2, -0.8, -1.8])
    torch.testing.assert_close(a2po.a2po_surrogate(ratio, correction, advantages, 0.2), expected)
    ppo = torch.min(ratio * advantages, ratio.clamp(0.8, 1.2) * advantages)
    assert torch.equal(a2po.a2po_surrogate(ratio, torch.ones(4), advantages, 0.2), ppo)


def test_semi_greedy_and_other_orders():
    scores = np.array([0.1, 0.5, 0.3, 0.9, 0.2])  # ranking: 3, 1, 2, 4, 0
    draws = np.random.default_rng(7)
    picks = [int(draws.integers(n)) for n in (4, 2)]  # the random picks among the 4, then 2 agents left
    ranking = [3, 1, 2, 4, 0]
    expected = [ranking.pop(0)]
    expected.append(ranking.pop(picks[0]))
    expected.append(ranking.pop(0))
    expected.append(ranking.pop(picks[1]))
    expected.append(ranking.pop(0))
    assert a2po.semi_greedy_order(scores, np.random.default_rng(7)) == expected
    for seed in range(20):
        order = a2po.semi_greedy_order(scores, np.random.default_rng(seed))
        assert sorted(order) == list(range(5))
        for k in (0, 2, 4):  # even positions take the best agent left
            assert scores[order[k]] == max(scores[order[k:]])
    assert a2po.agent_order("cyclic", np.zeros(3), 4, None) == [1, 2, 0]
    assert sorted(a2po.agent_order("random", np.zeros(4), 0, np.random.default_rng(0))) == [0, 1, 2, 3]

    advantages = np.array([[[2.0, -1.0], [4.0, 3.0]]])  # (T=1, E=2, N=2)
    values = np.array([[[1.0, 2.0], [2.0, 1.0]]])
    alive = np.array([[[1.0, 1.0], [1.0, 0.0]]])  # agent 1 is dead in env 1: that step does not count
    np.testing.assert_allclose(a2po.agent_scores(advantages, values, alive), [2.0, 0.5])


def test_update_schedule():
    assert a2po.update_schedule([2, 0], 2, "agent") == [(1, 2, True), (1, 2, False), (2, 0, True), (2, 0, False)]
    assert a2po.update_schedule([2, 0], 2, "ppo") == [(1, 2, True), (2, 0, True), (1, 2, True), (2, 0, True)]


def test_truncated_is_gae_is_sb3_gae_when_ratios_are_one():
    rng = np.random.default_rng(0)
    T, n_envs, gamma, lam = 9, 3, 0.99, 0.95
    rewards = rng.normal(size=(T, n_envs)).astype(np.float32)
    values = rng.normal(size=(T, n_envs)).astype(np.float32)
    starts = np.zeros((T, n_envs), np.float32)
    starts[0], starts[3, 0], starts[6, 2], starts[7, 2] = 1, 1, 1, 1  # episode boundaries inside the rollout
    last_values = rng.normal(size=n_envs).astype(np.float32)
    last_dones = np.array([0.0, 1.0, 0.0], np.float32)

    sb3 = RolloutBuffer(T, spaces.Box(-1, 1, (1,)), spaces.Discrete(2), "cpu", lam, gamma, n_envs)
    for t in range(T):
        sb3.add(np.zeros((n_envs, 1)), np.zeros((n_envs, 1)), rewards[t], starts[t], torch.tensor(values[t]),
                torch.zeros(n_envs))  # fmt: skip
    sb3.compute_returns_and_advantage(torch.tensor(last_values), last_dones)

    args = (rewards, values, starts, last_values, last_dones, gamma, lam)
    # SB3 computes in float32: each step of the recursion adds 3 terms of size below 5, over T steps.
    tol = sum_tolerance(terms=3 * T, magnitude=5.0)
    np.testing.assert_allclose(a2po.truncated_is_gae(*args), sb3.advantages, **tol)
    ones, above_one = np.ones((T, n_envs)), np.full((T, n_envs), 3.0)  # min(1, w) caps the traces at lambda
    np.testing.assert_allclose(a2po.truncated_is_gae(*args, ones), sb3.advantages, **tol)
    np.testing.assert_allclose(a2po.truncated_is_gae(*args, above_one), sb3.advantages, **tol)

    # w = 0 cuts every trace: one-step TD errors, bootstrapped as GAE is.
    next_values = np.concatenate([values[1:], last_values[None]])
    non_terminal = 1.0 - np.concatenate([starts[1:], last_dones[None]])
    td = rewards + gamma * next_values * non_terminal - values
    td_tol = sum_tolerance(terms=3, magnitude=5.0)  # one step: r + gamma V' (1 - done) - V
    np.testing.assert_allclose(a2po.truncated_is_gae(*args, np.zeros((T, n_envs))), td, **td_tol)
    # A weight at step k cuts only the traces through k: steps from k on keep plain GAE.
    half = np.ones((T, n_envs))
    half[5] = 0.5
    cut = a2po.truncated_is_gae(*args, half)
    np.testing.assert_allclose(cut[5:], sb3.advantages[5:], **tol)
    assert not np.allclose(cut[4, 1], sb3.advantages[4, 1])


def test_chunk_layout_and_recomputed_log_probs_match_the_rollout():
    """The current actor's log-probs, recomputed in one forward, equal those stored at rollout time."""
    torch.manual_seed(0)
    T, E, N, D, A, L = 20, 3, 2, 5, 4, 10
    actor = RecurrentActor(D, N, A, True, hidden_size=16)
    buffer = MultiAgentRolloutBuffer(T, E, N, D, 3, spaces.Discrete(A), 16, 0.99, 0.95)
    buffer.reset()
    hidden, starts = actor.initial_state(E), np.ones(E, np.float32)
    for t in range(T):
        obs = np.random.default_rng(t).normal(size=(E, N, D)).astype(np.float32)
        masks = np.ones((E, N, A), np.float32)
        masks[:, 1, 0] = 0
        with torch.no_grad():
            out, _, new_hidden = actor(torch.tensor(obs)[None], hidden, torch.tensor(starts)[None])
            dist = action_distribution(out[0], None, torch.tensor(masks))
            actions = dist.get_actions()
            log_probs = dist.log_prob(actions).reshape(E, N)
        buffer.add_step(obs, actions.reshape(E, N).numpy(), np.zeros((E, N), np.float32), starts, log_probs,
                        np.zeros((E, 3), np.float32), np.ones((E, N), np.float32), masks, hidden)  # fmt: skip
        hidden, starts = new_hidden, np.float32(t % 7 == 6) * np.ones(E, np.float32)

    stored = buffer.per_agent(buffer.log_probs)
    np.testing.assert_array_equal(a2po.from_chunks(a2po.to_chunks(stored, L), E), stored)  # a reshape: exact
    for mb in buffer.recurrent_chunks(L, 3):
        np.testing.assert_array_equal(a2po.to_chunks(stored, L)[:, mb.index], mb.old_log_probs.numpy())
    recomputed = a2po.rollout_log_probs(actor, buffer, L, torch.device("cpu"))
    # One step at a time against one forward per chunk, in float32: a step adds about D + 4 x 16 terms
    # of size below 1, and the hidden state carries rounding over the L steps of a chunk.
    np.testing.assert_allclose(recomputed, stored, **sum_tolerance(terms=L * (D + 4 * 16)))


# ---- Whole runs ------------------------------------------------------------------------------------
@pytest.mark.parametrize("loop_order", ["agent", "ppo"])
def test_one_agent_update_equals_mappo(tmp_path, loop_order):
    """One agent: no preceding agents, clip eps_1 = eps, plain GAE -> the same weights as MAPPO after a
    PS update and a LoRA update (same seeds, same batches)."""
    # a large step so that some ratios leave the clip range: the clip itself is compared too
    # and the same phase 2 in both (their defaults differ: MAPPO's is the authors', A2PO's loralib's)
    common = dict(total_timesteps=400, rank=4, switch_step=200, learning_rate=5e-3, update_epochs=8, num_minibatches=1,
                  lora_init="peft", lora_full_rank="none", lora_learning_rate=3e-4)
    m_dir = mappo.main(quick_args(mappo, tmp_path, ONE_AGENT, "mappo", **common))
    a_dir = a2po.main(quick_args(a2po, tmp_path, ONE_AGENT, "a2po", loop_order=loop_order, **common))
    m, m_adapters, _ = load_checkpoint(m_dir)
    a, a_adapters, _ = load_checkpoint(a_dir)
    assert a["algo"] == "a2po" and a["phase"] == m["phase"] == 2
    for part in ("actor", "critic"):
        for key, value in m[part].items():
            assert torch.equal(value, a[part][key]), (part, key)
    for layer, entry in m_adapters.items():
        assert entry["lora_B"].abs().max() > 0
        assert torch.equal(entry["lora_B"], a_adapters[layer]["lora_B"]), layer
    assert float(read_csv(m_dir)[0]["losses/clipfrac"]) > 0
    for key in ("losses/policy_loss", "losses/value_loss", "losses/approx_kl", "losses/clipfrac"):
        assert [r[key] for r in read_csv(m_dir)] == [r[key] for r in read_csv(a_dir)], key


@pytest.mark.parametrize("env", [MUJOCO, COMBAT])
@pytest.mark.parametrize("rank", [0, 8])
def test_smoke_with_and_without_lora_switch(tmp_path, env, rank):
    extra = dict(rank=8, switch_step=400) if rank else dict(agent_order="random", loop_order="agent")
    run_dir = a2po.main(quick_args(a2po, tmp_path, env, f"{env}-{rank}", **extra))
    rows = read_csv(run_dir)
    assert len(rows) == 4
    for key in ("losses/policy_loss", "losses/value_loss", "losses/entropy", "eval/episodic_return"):
        assert np.isfinite(last(rows, key)), key
    assert all(abs(float(r["losses/correction"]) - 1) <= 0.1 for r in rows)  # eps_o = clip / 2
    assert any(float(r["losses/correction"]) != 1.0 for r in rows)  # later agents see the earlier ones' change
    backbone, adapters, _ = load_checkpoint(run_dir)
    assert backbone["args"]["loop_order"] == ("agent" if env == MUJOCO or not rank else "ppo")
    if rank:
        assert [int(float(r["phase"])) for r in rows] == [1, 1, 2, 2]
        assert last(rows, "lora/switch_max_output_diff") < 1e-5
        spec, args = _spec_and_args(env)
        adapted = [m for m in a2po.make_actor(spec, args, "cpu").modules() if hasattr(m, "lora_rank")]
        n_agents = spec.n_agents
        n_extra = n_agents * sum(8 * (m.in_features + m.out_features) for m in adapted)
        assert last(rows, "params/actor_trainable") == n_extra
        # phase 2, agent by agent: every agent's adapters moved, each from its own samples only
        for entry in adapters.values():
            assert (entry["lora_B"].flatten(1).abs().amax(1) > 0).all()


def _spec_and_args(env: str):
    from sb3_lorasa.vec_envs import EnvSpec, make_array_env

    return EnvSpec.of(make_array_env(env)), a2po.Args(env=env)


@pytest.mark.parametrize("options", [{}, dict(critic="recurrent", layer_norm="every-layer")],
                         ids=["mlp critic", "the authors' networks"])
def test_resume_equals_straight_run(tmp_path, options):
    """N steps, stop, resume to 2N == 2N straight (the run switches to LoRA in the first half); a
    recurrent critic runs on each agent's turn on that agent's columns and keeps its hidden state."""
    common = dict(rank=4, switch_step=400, **options)
    straight = a2po.main(quick_args(a2po, tmp_path, COMBAT, "straight", total_timesteps=1600, **common))
    first = a2po.main(quick_args(a2po, tmp_path, COMBAT, "halves", total_timesteps=800, **common))
    resumed = a2po.main(replace(quick_args(a2po, tmp_path, COMBAT, "x", total_timesteps=1600), resume=str(first)))
    assert resumed == first
    a, a_adapters, _ = load_checkpoint(straight)
    b, b_adapters, _ = load_checkpoint(resumed)
    assert a["global_step"] == b["global_step"] == 1600
    assert a["order_rng"] == b["order_rng"]
    for part in ("actor", "critic"):
        for key, value in a[part].items():
            assert torch.equal(value, b[part][key]), (part, key)
    for layer, entry in a_adapters.items():
        assert torch.equal(entry["lora_A"], b_adapters[layer]["lora_A"])
        assert torch.equal(entry["lora_B"], b_adapters[layer]["lora_B"])
    straight_rows, resumed_rows = read_csv(straight), read_csv(resumed, "progress_resumed_at_800.csv")
    for key in ("losses/policy_loss", "losses/correction", "losses/approx_kl", "eval/episodic_return"):
        assert last(straight_rows, key) == last(resumed_rows, key), key


def test_defaults_and_bad_flags(tmp_path):
    combat = a2po.resolve_args(a2po.Args(env=COMBAT), discrete=True)
    mujoco = a2po.resolve_args(a2po.Args(env=MUJOCO, clip_coef=0.3), discrete=False)
    assert (combat.loop_order, combat.others_clip) == ("ppo", 0.1)
    assert (mujoco.loop_order, mujoco.others_clip) == ("agent", 0.15)
    with pytest.raises(ConfigError, match=r"--others-clip must lie in \(0, 1\)"):
        a2po.main(quick_args(a2po, tmp_path, COMBAT, "bad", others_clip=1.5))
    with pytest.raises(ConfigError, match="--loop-order must be agent or ppo"):
        a2po.main(quick_args(a2po, tmp_path, COMBAT, "bad", loop_order="sideways"))
