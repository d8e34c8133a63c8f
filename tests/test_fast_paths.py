"""The fast paths of the rollout and the update give what the plain paths give.

- `sample_actions` draws the same actions and log-probs as SB3's distribution objects;
- the no-grad weight cache of `AgentLinear` equals the forward with autograd and is refreshed by
  every parameter update;
- `agents=` (a subset of agents' columns) equals the full forward, outputs and gradients.
"""

import numpy as np
import pytest
import torch
from _tolerance import sum_tolerance
from gymnasium import spaces
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution

from sb3_lorasa.buffer import MultiAgentRolloutBuffer
from sb3_lorasa.distributions import action_distribution, action_log_probs, flat_actions, sample_actions
from sb3_lorasa.lora import AgentGRU, AgentLinear, add_lora, merge_lora
from sb3_lorasa.networks import Critic, RecurrentActor

N, OBS, ACT, H = 4, 7, 5, 16
F64 = torch.float64
# A Gaussian log-prob adds about 3 terms per action dimension ((u - m)^2 / 2 s^2, log s, the constant),
# each below 15 in size here (the tanh correction log(1 - tanh(u)^2 + 1e-6) is at most 14 per dim).
LOG_PROB_TOL = sum_tolerance(terms=3 * ACT, magnitude=15.0)
# The actor in float64 (the algebra tests): an output adds about OBS + 3 H terms per layer over 5 steps,
# each below 10 in size (parameters 0.3 N(0, 1), inputs N(0, 1)); gradients sum that over 5 x 3 rows.
ACTOR_TOL = sum_tolerance(terms=5 * (OBS + 3 * H) * 4, magnitude=10.0, dtype=F64)
GRAD_TOL = sum_tolerance(terms=15 * 5 * (OBS + 3 * H) * 4, magnitude=10.0, dtype=F64)


def randomise(module: torch.nn.Module, seed: int = 0) -> None:
    """Random values in every parameter (adapters included, so that B A is not zero)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)


# ---- sample_actions ----------------------------------------------------------------------------
@pytest.mark.parametrize("masked", [False, True])
def test_categorical_fast_path_draws_what_sb3_draws(masked):
    torch.manual_seed(0)
    logits = torch.randn(6, N, ACT) * 3
    masks = (torch.rand(6, N, ACT) < 0.6).float() if masked else None
    if masks is not None:
        masks[..., 0] = 1.0  # at least one legal action
    torch.manual_seed(1)
    dist = action_distribution(logits, None, masks)
    expected = dist.get_actions().reshape(6, N)
    expected_log_probs = dist.log_prob(expected.reshape(-1)).reshape(6, N)
    torch.manual_seed(1)
    actions, log_probs = sample_actions(logits, None, masks)
    assert torch.equal(actions, expected)
    assert torch.equal(log_probs, expected_log_probs)
    if masks is not None:
        assert bool((masks.gather(-1, actions.unsqueeze(-1)) > 0).all())


def test_gaussian_fast_path_draws_what_sb3_draws():
    torch.manual_seed(0)
    mean = torch.randn(6, N, ACT)
    log_std = (torch.randn(N, ACT) * 0.5).expand_as(mean)
    torch.manual_seed(1)
    dist = action_distribution(mean, log_std, None)
    expected = dist.get_actions().reshape(6, N, ACT)
    expected_log_probs = dist.log_prob(flat_actions(expected, False)).reshape(6, N)
    torch.manual_seed(1)
    actions, log_probs = sample_actions(mean, log_std, None)
    assert torch.equal(actions, expected)
    torch.testing.assert_close(log_probs, expected_log_probs, **LOG_PROB_TOL)


def test_gaussian_fast_path_gives_the_tanh_squashed_ratio():
    """The buffer stores u and log N(u); PPO's ratio equals that of SB3's squashed Gaussian."""
    torch.manual_seed(0)
    mean, log_std = torch.randn(6, N, ACT), torch.randn(6, N, ACT) * 0.3
    u, old_log_prob = sample_actions(mean, log_std, None)
    new_mean, new_log_std = mean + 0.1 * torch.randn_like(mean), log_std + 0.05
    new_log_prob = action_distribution(new_mean, new_log_std, None).log_prob(flat_actions(u, False)).reshape(6, N)

    def squashed(m: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        dist = SquashedDiagGaussianDistribution(ACT).proba_distribution(m.reshape(-1, ACT), s.reshape(-1, ACT))
        return dist.log_prob(torch.tanh(u).reshape(-1, ACT), u.reshape(-1, ACT)).reshape(6, N)

    # Compared as log-ratios: an absolute error in log r is the relative error of the ratio r itself.
    ours, theirs = new_log_prob - old_log_prob, squashed(new_mean, new_log_std) - squashed(mean, log_std)
    torch.testing.assert_close(ours, theirs, **sum_tolerance(terms=2 * 3 * ACT, magnitude=15.0))


# ---- the weight cache ----------------------------------------------------------------------------
def actor_and_inputs(sharing: str = "ps", lora: bool = True, discrete: bool = True, seed: int = 0,
                     dtype: torch.dtype = torch.float32):
    torch.manual_seed(seed)
    clusters = [0, 1, 0, 1] if sharing == "seps" else None
    actor = RecurrentActor(OBS, N, ACT, discrete, H, sharing, clusters)
    if lora:
        add_lora(actor, 3)
    randomise(actor, seed)
    obs, hidden = torch.randn(5, 3, N, OBS, dtype=dtype), torch.randn(3, N, H, dtype=dtype)
    starts = (torch.rand(5, 3) < 0.3).to(dtype)
    return actor.to(dtype), (obs, hidden, starts)


def outputs(actor, inputs, agents=None):
    return [t for t in actor(*inputs, agents) if t is not None]


@pytest.mark.parametrize("mode", [torch.no_grad, torch.inference_mode])
def test_cached_weights_equal_the_autograd_forward(mode):
    actor, inputs = actor_and_inputs()
    expected = [t.detach() for t in outputs(actor, inputs)]
    with mode():
        first, again = outputs(actor, inputs), outputs(actor, inputs)  # the second call uses the cache
    assert actor.fc1._cache is not None
    for e, a, b in zip(expected, first, again, strict=True):
        assert torch.equal(a, e) and torch.equal(b, e)


def test_training_after_a_rollout_uses_fresh_weights():
    actor, inputs = actor_and_inputs()
    optimizer = torch.optim.Adam([p for p in actor.parameters() if p.requires_grad], lr=0.05)
    with torch.inference_mode():
        before = outputs(actor, inputs)  # fills the cache
    loss = sum(t.square().mean() for t in outputs(actor, inputs))
    loss.backward()
    optimizer.step()
    expected = [t.detach() for t in outputs(actor, inputs)]  # autograd: never cached
    for mode in (torch.no_grad, torch.inference_mode):
        with mode():
            after = outputs(actor, inputs)
        for e, a, b in zip(expected, after, before, strict=True):
            assert torch.equal(a, e) and not torch.equal(a, b)


def test_cache_follows_load_state_dict_new_adapters_and_alpha():
    layer = AgentLinear(6, 5, N, n_groups=2, group_of_agent=[0, 1, 1, 0])
    x = torch.randn(3, N, 6)
    with torch.no_grad():
        y0 = layer(x)
        other = AgentLinear(6, 5, N, n_groups=2, group_of_agent=[0, 1, 1, 0])
        layer.load_state_dict(other.state_dict())
        assert torch.equal(layer(x), other(x)) and not torch.equal(layer(x), y0)
        layer.add_lora(2)
        layer.lora_B.normal_()
        with_lora = layer(x)
        assert not torch.equal(with_lora, other(x))
        layer.lora_alpha = 5.0
        assert not torch.equal(layer(x), with_lora)
    assert torch.equal(layer(x).detach(), torch.no_grad()(layer)(x))


def test_merged_actor_equals_the_cached_lora_actor():
    actor, inputs = actor_and_inputs(dtype=F64)
    merged = merge_lora(actor)
    with torch.inference_mode():
        for a, b in zip(outputs(actor, inputs), outputs(merged, inputs), strict=True):
            torch.testing.assert_close(a, b, **ACTOR_TOL)


# ---- a subset of agents -------------------------------------------------------------------------
@pytest.mark.parametrize("sharing", ["ps", "nps", "mtl", "seps"])
@pytest.mark.parametrize("lora", [False, True])
@pytest.mark.parametrize("discrete", [True, False])
def test_subset_forward_and_gradients_equal_the_full_forward(sharing, lora, discrete):
    actor, (obs, hidden, starts) = actor_and_inputs(sharing, lora, discrete, dtype=F64)
    for agents in ([2], [0, 3]):
        index = torch.tensor(agents)
        weights = [torch.randn(t.shape, dtype=F64) for t in outputs(actor, (obs, hidden, starts))]
        full = outputs(actor, (obs, hidden, starts))
        actor.zero_grad()
        # the loss reads only the chosen columns (hidden_T: its agent axis is 1, not 2)
        picked = [(t * w).index_select(1 if t.dim() == 3 else 2, index) for t, w in zip(full, weights, strict=True)]
        sum(t.sum() for t in picked).backward()
        full_grads = {n: p.grad.clone() for n, p in actor.named_parameters() if p.grad is not None}
        sub = outputs(actor, (obs[:, :, index], hidden[:, index], starts), index)
        for f, s in zip(full, sub, strict=True):
            torch.testing.assert_close(s, f.index_select(1 if f.dim() == 3 else 2, index), **ACTOR_TOL)
        actor.zero_grad()
        sub_weights = [w.index_select(1 if w.dim() == 3 else 2, index) for w in weights]
        sum((t * w).sum() for t, w in zip(sub, sub_weights, strict=True)).backward()
        for name, p in actor.named_parameters():
            if name in full_grads:
                torch.testing.assert_close(p.grad, full_grads[name], **GRAD_TOL, msg=name)
            else:
                assert p.grad is None or not p.grad.any(), name


def test_subset_critic_equals_the_full_critic():
    torch.manual_seed(0)
    critic = Critic(9, N, H).to(F64)
    state = torch.randn(5, 3, 9, dtype=F64)
    full = critic(state)
    full[..., [1, 3]].sum().backward()
    grads = [p.grad.clone() for p in critic.parameters()]
    critic.zero_grad()
    sub = critic(state, torch.tensor([1, 3]))
    torch.testing.assert_close(sub, full[..., [1, 3]], **ACTOR_TOL)
    sub.sum().backward()
    for p, g in zip(critic.parameters(), grads, strict=True):
        torch.testing.assert_close(p.grad, g, **GRAD_TOL)


def fill_buffer(buffer: MultiAgentRolloutBuffer, rng: np.random.Generator, random_masks: bool) -> None:
    """Fill `buffer` with random steps (episode ends, deaths and action masks random or none)."""
    T, E = buffer.buffer_size, buffer.num_envs
    buffer.reset()
    for _ in range(T):
        buffer.add_step(
            rng.normal(size=(E, N, OBS)).astype(np.float32),
            rng.integers(ACT, size=(E, N)),
            rng.normal(size=(E, N)).astype(np.float32),
            (rng.random(E) < (0.1 if random_masks else 0.0)).astype(np.float32),
            torch.randn(E, N),
            rng.normal(size=(E, 9)).astype(np.float32),
            (rng.random((E, N)) < (0.9 if random_masks else 1.0)).astype(np.float32),
            (rng.random((E, N, ACT)) < (0.7 if random_masks else 1.0)).astype(np.float32),
            torch.randn(E, N, H),
        )
    buffer.set_values(torch.randn(T, E, N), torch.randn(T, E, N))
    buffer.compute_returns_and_advantage(torch.zeros(E * N), np.zeros(E * N))


def test_buffer_chunks_of_one_agent_are_the_columns_of_the_full_chunks():
    T, E, L = 20, 3, 5
    rng = np.random.default_rng(0)
    buffer = MultiAgentRolloutBuffer(T, E, N, OBS, 9, spaces.Discrete(ACT), H, 0.99, 0.95)
    fill_buffer(buffer, rng, random_masks=True)
    full = list(buffer.recurrent_chunks(L, 2, torch.Generator().manual_seed(3)))
    one = list(buffer.recurrent_chunks(L, 2, torch.Generator().manual_seed(3), agents=[2]))
    for f, o in zip(full, one, strict=True):
        assert torch.equal(o.index, f.index) and o.agents.tolist() == [2] and f.agents is None
        for field in ("obs", "actions", "old_log_probs", "advantages", "returns", "old_values_norm", "alive"):
            assert torch.equal(getattr(o, field), getattr(f, field)[:, :, [2]]), field
        assert torch.equal(o.action_masks, f.action_masks[:, :, [2]])
        assert torch.equal(o.hidden, f.hidden[:, [2]])
        assert torch.equal(o.states, f.states) and torch.equal(o.episode_starts, f.episode_starts)


# ---- the agent-major rollout forward ------------------------------------------------------------
@pytest.mark.parametrize("sharing", ["ps", "nps", "mtl", "seps"])
@pytest.mark.parametrize("lora", [False, True])
@pytest.mark.parametrize("discrete", [True, False])
def test_agent_major_forward_equals_the_training_layout_bit_for_bit(sharing, lora, discrete):
    """Outside autograd the actor runs agent-major when its trunk has per-agent weights; the
    outputs are the autograd forward's (time-major, `(T, B, N)`) to the last bit, also on a subset."""
    actor, (obs, hidden, starts) = actor_and_inputs(sharing, lora, discrete)
    assert actor.fc1.per_agent == (sharing in ("nps", "seps") or lora)
    for agents in (None, torch.tensor([3, 1])):
        columns = slice(None) if agents is None else agents
        inputs = (obs[:, :, columns], hidden[:, columns], starts)
        expected = [t.detach() for t in outputs(actor, inputs, agents)]
        for mode in (torch.no_grad, torch.inference_mode):
            with mode():
                for e, a in zip(expected, outputs(actor, inputs, agents), strict=True):
                    assert torch.equal(a, e) and a.shape == e.shape


@pytest.mark.parametrize("lora", [False, True])
def test_agent_major_layer_and_gru_equal_the_plain_layout(lora):
    torch.manual_seed(0)
    layer = AgentLinear(6, 5, N, n_groups=2, group_of_agent=[0, 1, 1, 0])
    gru = AgentGRU(6, H, N, n_groups=N)
    if lora:
        layer.add_lora(2)
        gru.input_proj.add_lora(2)
        randomise(layer)
        randomise(gru)
    x, h0, starts = torch.randn(5, 3, N, 6), torch.randn(3, N, H), (torch.rand(5, 3) < 0.3).float()
    with torch.no_grad():
        assert torch.equal(layer(x.permute(2, 0, 1, 3), agent_major=True), layer(x).permute(2, 0, 1, 3))
        outs, h = gru(x.permute(2, 0, 1, 3), h0.transpose(0, 1), starts, agent_major=True)
        expected_outs, expected_h = gru(x, h0, starts)
    assert torch.equal(outs, expected_outs.permute(2, 0, 1, 3)) and torch.equal(h, expected_h.transpose(0, 1))
    with pytest.raises(ValueError, match="agents"):
        layer(x, agent_major=True)


# ---- log-probs without distribution objects ---------------------------------------------------------
@pytest.mark.parametrize("kind", ["categorical", "masked", "gaussian"])
def test_action_log_probs_equal_sb3_log_probs(kind):
    torch.manual_seed(0)
    out = torch.randn(4, 6, N, ACT) * 3
    log_std = None if kind != "gaussian" else (torch.randn(N, ACT) * 0.5).expand_as(out)
    masks = (torch.rand(4, 6, N, ACT) < 0.6).float() if kind == "masked" else None
    if masks is not None:
        masks[..., 0] = 1.0
    dist = action_distribution(out, log_std, masks)
    actions = dist.get_actions()
    expected = dist.log_prob(actions).reshape(4, 6, N)
    shaped = actions.reshape(4, 6, N) if log_std is None else actions.reshape(4, 6, N, ACT)
    stored = shaped.float() if log_std is None else shaped  # SB3's buffer stores discrete actions as floats
    assert torch.equal(action_log_probs(out, log_std, masks, stored), expected)


def test_chunked_fields_are_cut_once_and_refreshed_when_the_buffer_changes():
    T, E, L = 10, 2, 5
    rng = np.random.default_rng(0)
    buffer = MultiAgentRolloutBuffer(T, E, N, OBS, 9, spaces.Discrete(ACT), H, 0.99, 0.95)

    fill_buffer(buffer, rng, random_masks=False)
    first = buffer.chunked_fields(L)
    assert buffer.chunked_fields(L) is first  # the epochs and turns of one update share it
    assert torch.equal(first["obs"], torch.as_tensor(buffer.chunked(buffer.per_agent(buffer.observations), L)))
    returns = first["returns"].clone()
    buffer.compute_returns_and_advantage(torch.ones(E * N), np.zeros(E * N))
    assert not torch.equal(buffer.chunked_fields(L)["returns"], returns)
    fill_buffer(buffer, rng, random_masks=False)
    assert buffer.chunked_fields(L) is not first
    assert torch.equal(buffer.chunked_fields(L)["obs"], buffer.chunked(buffer.per_agent(buffer.observations), L))


@pytest.mark.parametrize("sharing", ["nps", "seps"])
def test_copy_after_an_optimiser_step_leaves_the_cache_behind(sharing):
    """The cache may hold inference-mode views of a parameter; once the optimiser has changed the
    parameter torch forbids touching them, so copies (evaluation's merge_lora) must not carry them."""
    actor, inputs = actor_and_inputs(sharing, lora=False)
    with torch.inference_mode():
        outputs(actor, inputs)
    optimizer = torch.optim.Adam(actor.parameters(), lr=0.05)
    sum(t.square().mean() for t in outputs(actor, inputs)).backward()
    optimizer.step()
    expected = [t.detach() for t in outputs(actor, inputs)]
    with torch.inference_mode():
        for e, a in zip(expected, outputs(merge_lora(actor), inputs), strict=True):
            assert torch.equal(a, e)
