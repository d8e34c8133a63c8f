"""The critic's forward equals its definition (`Critic.forward_by_definition`: `net(cat([state, one-hot id_i]))`
for every agent i), values and gradients."""

import pytest
import torch
from _tolerance import sum_tolerance

from sb3_lorasa.networks import Critic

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
