"""Phase-2 parameterisations: both adapter inits, full-rank deltas on narrow layers, the per-dim ratio."""

import math

import pytest
import torch
from _tolerance import sum_tolerance

from sb3_lorasa.distributions import action_log_probs
from sb3_lorasa.lora import (
    AgentLinear,
    add_lora,
    count_parameters,
    load_lora_state_dict,
    lora_parameters,
    lora_state_dict,
    merge_lora,
    narrow_layers,
)
from sb3_lorasa.networks import RecurrentActor, full_rank_layers

N, OBS, ACT, RANK = 3, 7, 2, 8
OPTIONS = [(init, full) for init in ("peft", "authors") for full in ("none", "std", "narrow")]
F64 = torch.float64
# The equivalences below are algebra, checked in float64: an output of the OBS -> 16 -> GRU -> ACT
# actor over 4 steps adds about 4 (OBS + 4 x 16) terms of size below 10.
ACTOR_TOL = sum_tolerance(terms=4 * (OBS + 4 * 16), magnitude=10.0, dtype=F64)


def continuous_actor() -> RecurrentActor:
    torch.manual_seed(0)
    return RecurrentActor(OBS, N, ACT, discrete=False, hidden_size=16)


def adapted_actor(init: str, full: str) -> RecurrentActor:
    actor = continuous_actor()
    add_lora(actor, RANK, None, None, init, full_rank_layers(actor, RANK, full, None))
    return actor


def inputs(T: int = 4, B: int = 5, dtype: torch.dtype = torch.float32):
    torch.manual_seed(1)
    obs = torch.randn(T, B, N, OBS, dtype=dtype)
    starts = torch.zeros(T, B, dtype=dtype)
    starts[2, 1] = 1.0
    return obs, torch.randn(B, N, 16, dtype=dtype), starts


def perturb(actor: RecurrentActor) -> None:
    with torch.no_grad():
        for p in lora_parameters(actor):
            p.normal_(std=0.3)


def test_full_rank_choices_pick_the_narrow_layers():
    actor = continuous_actor()
    assert narrow_layers(actor, RANK) == ["head.mean", "head.std_logit"]  # 2 actions, and the std's 1 input
    assert full_rank_layers(actor, RANK, "none", None) == []
    assert full_rank_layers(actor, RANK, "std", None) == ["head.std_logit"]
    assert full_rank_layers(actor, RANK, "narrow", None) == ["head.mean", "head.std_logit"]
    assert full_rank_layers(actor, RANK, "narrow", ["fc1", "fc2"]) == []  # only among the adapted layers
    with pytest.raises(ValueError, match="--lora-full-rank"):
        full_rank_layers(actor, RANK, "all", None)


@pytest.mark.parametrize("init, full", OPTIONS)
def test_switch_leaves_the_policy_unchanged(init, full):
    actor = continuous_actor().to(F64)
    obs, h0, starts = inputs(dtype=F64)
    with torch.no_grad():
        before = actor(obs, h0, starts)
        add_lora(actor, RANK, None, None, init, full_rank_layers(actor, RANK, full, None))
        after = actor(obs, h0, starts)
    for a, b in zip(after, before, strict=True):
        torch.testing.assert_close(a, b, **ACTOR_TOL)


@pytest.mark.parametrize("init, full", OPTIONS)
def test_merged_equals_unmerged(init, full):
    actor = adapted_actor(init, full).to(F64)
    perturb(actor)
    obs, h0, starts = inputs(dtype=F64)
    with torch.no_grad():
        unmerged = actor(obs, h0, starts)
        merged = merge_lora(actor)(obs, h0, starts)
    for a, b in zip(merged, unmerged, strict=True):
        torch.testing.assert_close(a, b, **ACTOR_TOL)


@pytest.mark.parametrize("init, full", OPTIONS)
def test_adapter_state_dict_round_trip(init, full):
    actor = adapted_actor(init, full)
    perturb(actor)
    state = lora_state_dict(actor)
    full_rank = full_rank_layers(actor, RANK, full, None)
    assert all(("delta" in entry) == (name in full_rank) for name, entry in state.items())
    fresh = load_lora_state_dict(continuous_actor(), state)
    obs, h0, starts = inputs()
    with torch.no_grad():
        for a, b in zip(fresh(obs, h0, starts), actor(obs, h0, starts), strict=True):
            assert torch.equal(a, b)
    assert count_parameters(fresh, trainable_only=True) == count_parameters(actor, trainable_only=True)


def test_adapter_kinds_must_match():
    low, full = adapted_actor("peft", "none"), adapted_actor("peft", "narrow")
    with pytest.raises(ValueError, match="layer 'head.mean': the module has a rank-8 adapter, the file a full-rank"):
        load_lora_state_dict(low, lora_state_dict(full))
    with pytest.raises(ValueError, match="the module has a full-rank delta, the file a rank-8 adapter"):
        load_lora_state_dict(full, lora_state_dict(low))
    bad = lora_state_dict(full)
    bad["head.mean"]["delta"] = torch.zeros(N, ACT + 1, 16)
    with pytest.raises(ValueError, match="saved full-rank delta"):
        load_lora_state_dict(continuous_actor(), bad)


def test_inits():
    torch.manual_seed(0)
    peft, authors = AgentLinear(16, 12, N), AgentLinear(16, 12, N)
    peft.add_lora(4, init="peft")
    authors.add_lora(4, init="authors")
    assert torch.all(peft.lora_B == 0) and peft.lora_A.abs().max() <= 1 / math.sqrt(16)
    assert torch.all(authors.lora_A == 0) and authors.lora_B.abs().max() <= 1 / math.sqrt(4)
    assert authors.lora_B.abs().max() > 0.8 / math.sqrt(4)  # drawn over the whole U(+-1/sqrt(r)) range
    assert authors.scaling == peft.scaling == 1.0  # alpha = r
    with pytest.raises(ValueError, match="init must be one of peft, authors"):
        AgentLinear(4, 4, N).add_lora(2, init="gaussian")


def test_full_rank_delta_counts_what_it_stores():
    actor = adapted_actor("peft", "narrow")
    head = 2 * 16 + 2 * 1  # mean (out 2 x in 16) and std (2 x 1) deltas, per agent
    trunk = sum(RANK * (layer.in_features + layer.out_features) for name, layer in actor.named_modules()
                if isinstance(layer, AgentLinear) and not name.startswith("head"))
    assert count_parameters(actor, trainable_only=True) == N * (trunk + head)


def test_first_adam_step_of_full_rank_delta_equals_the_ps_step():
    """One agent: the zero-initialised delta's gradient is the shared weight's, so its first Adam step
    moves the weight exactly as the same step on the PS weight does."""
    torch.manual_seed(0)
    ps = AgentLinear(1, 3, 1, bias=False)  # the std parameter's shape
    adapted = AgentLinear(1, 3, 1, bias=False)
    adapted.load_state_dict(ps.state_dict())
    adapted.add_lora(8, full_rank=True)
    x = torch.ones(5, 1, 1)
    target = torch.randn(5, 1, 3)
    steps = []
    for layer, params in ((ps, [ps.weight]), (adapted, [adapted.lora_delta])):
        optimizer = torch.optim.Adam(params, lr=3e-4, eps=1e-5)
        before = layer.agent_weight().detach().clone()
        ((layer(x) - target) ** 2).mean().backward()
        optimizer.step()
        steps.append(layer.agent_weight().detach() - before)
    # Adam's first step is lr g / (|g| + eps): a last-bit difference in g, where the two backward passes
    # sum in another order, moves it by about 1e-12 of itself, far below one float32 rounding step.
    torch.testing.assert_close(steps[1], steps[0], rtol=1e-6, atol=0)
    assert steps[0].abs().min() > 2.9e-4  # Adam's first step is lr per entry


def test_per_dim_log_probs_sum_to_the_joint_log_prob():
    torch.manual_seed(0)
    mean, log_std, actions = torch.randn(4, N, ACT), torch.randn(4, N, ACT) * 0.3, torch.randn(4, N, ACT)
    dims = action_log_probs(mean, log_std, None, actions, per_dim=True)
    assert dims.shape == (4, N, ACT)
    # About 3 terms per dim of size below 20 ((u - m)^2 / 2 s^2 with s >= e^-1, log s, the constant).
    tol = sum_tolerance(terms=3 * ACT, magnitude=20.0)
    torch.testing.assert_close(dims.sum(-1), action_log_probs(mean, log_std, None, actions), **tol)


def test_figure_3_counts_follow_the_default_phase_2():
    """`actor_sizes` (the parameter table, paper Figure 3) counts MAPPO's default phase 2: on a
    2-agent, 3-action MuJoCo actor the std (1 -> 3) and the mean head (64 -> 3) store full-rank
    deltas, 3 + 192 numbers per agent instead of the rank-8 products' 8 (1 + 3) + 8 (64 + 3)."""
    from sb3_lorasa.analysis import actor_sizes
    from sb3_lorasa.vec_envs import EnvSpec

    spec = EnvSpec(2, 17, 34, False, 3)  # n_agents, obs, state, discrete, actions
    low, full = actor_sizes(spec, 8, [0, 1], "none"), actor_sizes(spec, 8, [0, 1], "narrow")
    per_agent = (8 * (1 + 3) + 8 * (64 + 3)) - (1 * 3 + 64 * 3)
    assert low["PS+LoRA"][1] - full["PS+LoRA"][1] == 2 * per_agent
    assert low["PS"] == full["PS"] and low["NPS"] == full["NPS"]
