"""The critic's forward equals its definition (`Critic.forward_by_definition`: `net(cat([state, one-hot id_i]))`
for every agent i), values and gradients; the actor's LayerNorm placements; the recurrent critic's values
recomputed on the training chunks equal those of the rollout."""

import numpy as np
import pytest
import torch
from _tolerance import sum_tolerance
from gymnasium import spaces

from sb3_lorasa.buffer import MultiAgentRolloutBuffer
from sb3_lorasa.networks import Critic, RecurrentCritic

S, N, H = 11, 4, 16
F64 = torch.float64
# LayerNorm sums S + width (<= 19) terms, then three layers sum up to S + width, H and H terms; values
# stay below 20 (parameters 0.5 N(0, 1), states 3 N(0, 1) + 1). Gradients sum that over 2 x 5 x N rows.
VALUE_TOL = sum_tolerance(terms=4 * (S + 8 + 2 * H), magnitude=20.0, dtype=F64)
GRAD_TOL = sum_tolerance(terms=10 * N * 4 * (S + 8 + 2 * H), magnitude=20.0, dtype=F64)


def random_critic(width: int | None, seed: int = 0) -> Critic:
    critic = Critic(S, N, H, id_width=width).to(F64)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in critic.parameters():  # LayerNorm's affine parameters too, so that every term shows
            p.copy_(torch.randn(p.shape, generator=gen, dtype=F64) * 0.5)
    return critic


@pytest.mark.parametrize("width", [None, 8, 0], ids=["one-hot", "padded id", "no id"])
@pytest.mark.parametrize("agents", [None, [2, 0]], ids=["all agents", "subset"])
def test_critic_equals_its_definition(width, agents):
    critic = random_critic(width)
    gen = torch.Generator().manual_seed(1)
    state = torch.randn(2, 5, S, generator=gen, dtype=F64) * 3 + 1  # (T, B, S), off-centre like real states
    index = None if agents is None else torch.tensor(agents)

    fast = critic(state, index)
    reference = critic.forward_by_definition(state, index)
    assert fast.shape == (2, 5, N if agents is None else len(agents))
    torch.testing.assert_close(fast, reference, **VALUE_TOL)

    weights = torch.randn(fast.shape, generator=gen, dtype=F64)  # a loss that weighs every output
    fast_grads = torch.autograd.grad((fast * weights).sum(), list(critic.parameters()))
    reference_grads = torch.autograd.grad((critic.forward_by_definition(state, index) * weights).sum(),
                                          list(critic.parameters()))
    for name, a, b in zip([n for n, _ in critic.named_parameters()], fast_grads, reference_grads, strict=True):
        torch.testing.assert_close(a, b, **GRAD_TOL, msg=lambda m, name=name: f"{name}: {m}")


def test_critic_of_one_state_row():
    """A rollout step's state `(E, S)` and a single state `(S,)` give the same values as the definition."""
    critic = random_critic(None)
    state = torch.randn(3, S, dtype=F64, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(critic(state), critic.forward_by_definition(state), **VALUE_TOL)
    torch.testing.assert_close(critic(state[0]), critic.forward_by_definition(state[0]), **VALUE_TOL)


# The actor: 7 layers of up to 3H + S + N terms each, LayerNorms between them; values below 50.
ACTOR_TOL = sum_tolerance(terms=7 * (3 * H + S + N), magnitude=50.0, dtype=F64)


@pytest.mark.parametrize("layer_norm", ["input-gru", "every-layer"])
@pytest.mark.parametrize("width", [None, 8], ids=["one-hot", "padded id"])
@pytest.mark.parametrize("agents", [None, [3, 1]], ids=["all agents", "subset"])
def test_recurrent_critic_equals_its_definition(layer_norm, width, agents):
    """`--critic recurrent`: its forward (LayerNorm and fc1 once per state) gives the values, final hidden
    states and parameter gradients of its definition (each agent's row `[state, id_i]` through the body),
    over chunks with episode starts, from random hidden states."""
    T, B = 6, 3
    critic = RecurrentCritic(S, N, H, id_width=width, layer_norm=layer_norm).to(F64)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in critic.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=F64) * 0.5)
    index = None if agents is None else torch.tensor(agents)
    n = N if agents is None else len(agents)
    state = torch.randn(T, B, S, generator=gen, dtype=F64) * 3 + 1
    hidden = torch.randn(B, n, H, generator=gen, dtype=F64)
    starts = torch.zeros(T, B)
    starts[2, 1] = starts[4, 0] = 1.0

    fast, fast_hidden = critic(state, hidden, starts, index)
    reference, reference_hidden = critic.forward_by_definition(state, hidden, starts, index)
    assert fast.shape == (T, B, n) and fast_hidden.shape == (B, n, H)
    # each step's 7 layers carry the hidden state's rounding on over the chunk's T steps
    tol = sum_tolerance(terms=T * 7 * (3 * H + S + 8), magnitude=50.0, dtype=F64)
    torch.testing.assert_close(fast, reference, **tol)
    torch.testing.assert_close(fast_hidden, reference_hidden, **tol)

    weights = torch.randn(fast.shape, generator=gen, dtype=F64)
    fast_grads = torch.autograd.grad((fast * weights).sum(), list(critic.parameters()))
    reference_grads = torch.autograd.grad((reference * weights).sum(), list(critic.parameters()))
    grad_tol = sum_tolerance(terms=T * B * N * 7 * (3 * H + S + 8), magnitude=50.0, dtype=F64)
    for name, a, b in zip([n for n, _ in critic.named_parameters()], fast_grads, reference_grads, strict=True):
        torch.testing.assert_close(a, b, **grad_tol, msg=lambda m, name=name: f"{name}: {m}")
        assert a.abs().max() > 0, f"{name}: no gradient"  # every parameter counts, the id terms' included


def test_every_layer_norm_is_the_authors_placement_and_takes_bias_deltas():
    """`layer_norm="every-layer"`: fc -> ReLU -> LayerNorm for fc1, fc2, fc3 and fc6, as the authors'
    actor; the default has no such norms. With `add_lora(bias=True)` each of them gets per-agent deltas,
    and merged equals unmerged."""
    from sb3_lorasa.lora import add_lora, agent_norms, merge_lora
    from sb3_lorasa.networks import RecurrentActor

    torch.manual_seed(0)
    actor = RecurrentActor(S, N, 3, discrete=False, hidden_size=H, layer_norm="every-layer").to(F64)
    hidden = {f"hidden_norms.{name}" for name in ("fc1", "fc2", "fc3", "fc6")}
    assert set(agent_norms(actor)) == {"obs_norm", "gru_norm", *hidden}
    assert set(agent_norms(RecurrentActor(S, N, 3, discrete=False, hidden_size=H))) == {"obs_norm", "gru_norm"}
    with torch.no_grad():
        for p in actor.parameters():
            p.copy_(torch.randn_like(p) * 0.5)
    obs, h0, starts = torch.randn(5, 2, N, S, dtype=F64), torch.zeros(2, N, H, dtype=F64), torch.zeros(5, 2)

    def norm(x, name):
        m = agent_norms(actor)[name]
        return torch.nn.functional.layer_norm(x, (H,), m.weight, m.bias, m.eps)

    x = actor.obs_norm(torch.cat([obs, actor.agent_ids.expand(5, 2, N, N)], -1))
    for name in ("fc1", "fc2", "fc3"):
        x = norm(torch.relu(getattr(actor, name)(x)), f"hidden_norms.{name}")
    x, _ = actor.gru(x, h0, starts)
    x = norm(torch.relu(actor.fc6(actor.gru_norm(x))), "hidden_norms.fc6")
    mean, _, _ = actor(obs, h0, starts)
    torch.testing.assert_close(mean, actor.head(x)[0], **ACTOR_TOL)

    add_lora(actor, 4, bias=True)
    with torch.no_grad():
        for name, p in actor.named_parameters():
            if "lora" in name:
                p.copy_(torch.randn_like(p) * 0.5)
    assert all(m.adapted for m in agent_norms(actor).values())
    unmerged, _, _ = actor(obs, h0, starts)
    merged, _, _ = merge_lora(actor)(obs, h0, starts)
    torch.testing.assert_close(merged, unmerged, **ACTOR_TOL)
    assert (unmerged - mean).abs().max() > 1e-3  # the deltas act


@pytest.mark.parametrize("layer_norm", ["input-gru", "every-layer"])
def test_recurrent_critic_on_the_chunks_gives_the_rollouts_values(layer_norm):
    """`--critic recurrent`: stepped through a rollout with episode starts, storing its hidden state
    before each step, then run on the buffer's training chunks from the stored states, the critic gives
    every step the value it gave in the rollout, and hidden states enter only at the chunks' starts."""
    torch.manual_seed(0)
    T, E, L, D = 20, 3, 5, 2
    critic = RecurrentCritic(S, N, H, layer_norm=layer_norm)
    # the value layer starts with the authors' v_out gain, 1
    assert float(torch.linalg.svdvals(critic.body.head.weight[0].detach()).max()) == pytest.approx(1.0)
    buffer = MultiAgentRolloutBuffer(T, E, N, D, S, spaces.Discrete(3), H, 0.99, 0.95)
    buffer.reset()
    hidden, starts, values = critic.initial_state(E), np.ones(E, np.float32), []
    rng = np.random.default_rng(0)
    for _ in range(T):
        state = rng.normal(size=(E, S)).astype(np.float32)
        with torch.inference_mode():
            value, new_hidden = critic(torch.tensor(state)[None], hidden, torch.tensor(starts)[None])
        values.append(value[0])
        buffer.add_step(np.zeros((E, N, D), np.float32), np.zeros((E, N), np.int64), np.zeros((E, N), np.float32),
                        starts, torch.zeros(E, N), state, np.ones((E, N), np.float32), np.ones((E, N, 3), np.float32),
                        torch.zeros(E, N, H), critic_hidden=hidden)  # fmt: skip
        hidden, starts = new_hidden, (rng.random(E) < 0.15).astype(np.float32)
    values = torch.stack(values)
    buffer.set_values(values, values)
    np.testing.assert_array_equal(buffer.critic_hidden[0], 0.0)  # the first step starts from zeros
    for mb in buffer.recurrent_chunks(L, 2):
        # each chunk starts from the state stored at its first step: (C, N, H) like the actor's
        assert torch.equal(mb.critic_hidden, buffer.chunked(buffer.critic_hidden, L)[0][mb.index])
        recomputed, _ = critic(mb.states, mb.critic_hidden, mb.episode_starts)
        # one step at a time against one forward per chunk in float32: a step sums about S + N + 5 x H
        # terms of size below 1, and the hidden state carries rounding over the chunk's L steps
        torch.testing.assert_close(recomputed.detach(), mb.old_values_norm, **sum_tolerance(terms=L * (S + N + 5 * H)))
