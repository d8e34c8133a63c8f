"""Agent-indexed layers and adapters: equivalences with per-agent references and torch.nn.GRU."""

import pytest
import torch
from _tolerance import sum_tolerance
from torch import nn

from sb3_lorasa.lora import (
    AgentGRU,
    AgentLinear,
    add_lora,
    count_parameters,
    load_lora_state_dict,
    lora_parameters,
    lora_state_dict,
    merge_lora,
)

N_AGENTS = 4
GROUPINGS = {  # name -> (n_groups, group_of_agent)
    "ps": (1, None),
    "nps": (N_AGENTS, None),
    "grouped": (2, [0, 1, 1, 0]),
    "permuted": (N_AGENTS, [1, 0, 3, 2]),
}


# The equivalence tests are about the algebra, so they run in float64 (tests/_tolerance.py).
F64 = torch.float64
# One output of make_linear's layer adds in_f + rank + 1 = 8 terms (x W^T, the adapter, the bias),
# each below 10 in size (inputs are N(0, 1), the outputs about 3).
LINEAR_TOL = sum_tolerance(terms=8, magnitude=10.0, dtype=F64)


def make_linear(grouping: str, lora: bool, in_f: int = 5, out_f: int = 3) -> AgentLinear:
    """A float64 layer of the given grouping, with a non-zero rank-2 adapter when `lora`."""
    torch.manual_seed(0)
    n_groups, groups = GROUPINGS[grouping]
    layer = AgentLinear(in_f, out_f, N_AGENTS, n_groups, groups)
    if lora:
        layer.add_lora(rank=2, alpha=3.0)
        with torch.no_grad():  # non-zero B so the adapter term is exercised
            layer.lora_B.normal_()
    return layer.to(F64)


def loop_reference(layer: AgentLinear, x: torch.Tensor) -> torch.Tensor:
    """The definition, one agent at a time."""
    outputs = []
    for i in range(layer.n_agents):
        g = int(layer.group_of_agent[i])
        y = x[..., i, :] @ layer.weight[g].T + layer.bias[g]
        if layer.lora_A is not None:
            y = y + layer.scaling * (x[..., i, :] @ layer.lora_A[i].T) @ layer.lora_B[i].T
        outputs.append(y)
    return torch.stack(outputs, dim=-2)


class TinyActor(nn.Module):
    def __init__(self, n_groups: int = 1, groups=None) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(6)
        self.fc1 = AgentLinear(6, 8, N_AGENTS, n_groups, groups)
        self.gru = AgentGRU(8, 8, N_AGENTS, n_groups, groups)
        self.head = AgentLinear(8, 2, N_AGENTS, n_groups, groups)

    def forward(self, x, h0, starts):
        out, h = self.gru(torch.relu(self.fc1(self.norm(x))), h0, starts)
        return self.head(out), h


def actor_inputs(seed: int = 1, T: int = 6, B: int = 3, dtype: torch.dtype = torch.float32):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(T, B, N_AGENTS, 6, generator=g, dtype=dtype)
    h0 = torch.randn(B, N_AGENTS, 8, generator=g, dtype=dtype)
    starts = (torch.rand(T, B, generator=g) < 0.3).to(dtype)
    return x, h0, starts


# TinyActor in float64: a step's output goes through about 6 + 8 + 8 + 8 = 30 terms of size below
# 10 (LayerNorm, fc1, the GRU's two projections, the head), and rounding carries over its 6 steps.
ACTOR_TOL = sum_tolerance(terms=6 * 30, magnitude=10.0, dtype=F64)


@pytest.mark.parametrize("grouping", list(GROUPINGS))
@pytest.mark.parametrize("lora", [False, True])
def test_batched_forward_equals_per_agent_loop(grouping, lora):
    layer = make_linear(grouping, lora)
    x = torch.randn(7, 2, N_AGENTS, 5, dtype=F64)
    torch.testing.assert_close(layer(x), loop_reference(layer, x), **LINEAR_TOL)


def test_group_table_loaded_from_a_state_dict_is_used():
    """A layer's fast path for 'agent i uses group i' must follow a group table loaded later."""
    permuted = make_linear("permuted", lora=False)
    plain = make_linear("nps", lora=False)
    plain.load_state_dict(permuted.state_dict())
    x = torch.randn(5, N_AGENTS, 5, dtype=F64)
    torch.testing.assert_close(plain(x), loop_reference(permuted, x), **LINEAR_TOL)


def test_default_groups():
    assert AgentLinear(3, 3, 4).group_of_agent.tolist() == [0, 0, 0, 0]
    assert AgentLinear(3, 3, 4, n_groups=4).group_of_agent.tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("grouping", list(GROUPINGS))
def test_adding_adapters_leaves_outputs_unchanged(grouping):
    actor = TinyActor(*GROUPINGS[grouping]).to(F64)
    x, h0, starts = actor_inputs(dtype=F64)
    before, _ = actor(x, h0, starts)
    add_lora(actor, rank=3)
    after, _ = actor(x, h0, starts)
    # Equal up to float rounding: the adapted layer uses a batched matmul instead of F.linear.
    torch.testing.assert_close(after, before, **ACTOR_TOL)


def test_only_adapters_train_and_each_agent_only_through_its_own_adapter():
    actor = TinyActor()
    add_lora(actor, rank=2)
    adapters = {id(p) for p in lora_parameters(actor)}
    assert len(adapters) == 2 * 4  # fc1, gru.input_proj, gru.hidden_proj, head
    for p in actor.parameters():
        assert p.requires_grad == (id(p) in adapters)
    frozen = {n: p.detach().clone() for n, p in actor.named_parameters() if id(p) not in adapters}

    x, h0, starts = actor_inputs()
    before, _ = actor(x, h0, starts)
    optimizer = torch.optim.Adam(lora_parameters(actor), lr=1e-2)
    # A loss on agent 1 only: only agent 1's adapters may change, and only agent 1's output.
    loss = before[..., 1, :].pow(2).sum()
    loss.backward()
    for name, p in actor.named_parameters():
        if id(p) not in adapters:
            assert p.grad is None, name
    optimizer.step()
    for name, p in actor.named_parameters():
        if name in frozen:
            assert torch.equal(p, frozen[name]), name
    after, _ = actor(x, h0, starts)
    changed = (after - before).abs().amax(dim=(0, 1, 3))
    assert changed[1] > 1e-4
    assert torch.all(changed[[0, 2, 3]] == 0)


@pytest.mark.parametrize("grouping", list(GROUPINGS))
def test_merge_equals_unmerged_linear(grouping):
    layer = make_linear(grouping, lora=True)
    x = torch.randn(10, N_AGENTS, 5, dtype=F64)
    merged = merge_lora(layer)
    assert merged.lora_A is None and merged.n_groups == N_AGENTS
    torch.testing.assert_close(merged(x), layer(x), **LINEAR_TOL)


def test_merge_equals_unmerged_gru_actor():
    actor = TinyActor(*GROUPINGS["grouped"]).to(F64)
    add_lora(actor, rank=4, alpha=8.0)
    with torch.no_grad():
        for p in lora_parameters(actor):
            p.normal_(std=0.3)
    x, h0, starts = actor_inputs(dtype=F64)
    merged = merge_lora(actor)
    assert lora_parameters(merged) == []
    (y1, h1), (y2, h2) = actor(x, h0, starts), merged(x, h0, starts)
    torch.testing.assert_close(y1, y2, **ACTOR_TOL)
    torch.testing.assert_close(h1, h2, **ACTOR_TOL)


def test_agent_gru_equals_torch_gru_with_resets():
    torch.manual_seed(0)
    T, B, n_agents, n_in, hidden = 7, 3, 2, 4, 5
    ours = AgentGRU(n_in, hidden, n_agents).to(F64)
    ref = nn.GRU(n_in, hidden).to(F64)
    with torch.no_grad():
        ref.weight_ih_l0.copy_(ours.input_proj.weight[0])
        ref.weight_hh_l0.copy_(ours.hidden_proj.weight[0])
        ref.bias_ih_l0.copy_(ours.input_proj.bias[0])
        ref.bias_hh_l0.copy_(ours.hidden_proj.bias[0])
    x = torch.randn(T, B, n_agents, n_in, dtype=F64)
    h0 = torch.randn(B, n_agents, hidden, dtype=F64)
    starts = torch.zeros(T, B, dtype=F64)
    starts[3, 0] = starts[5, 2] = starts[0, 1] = 1
    out, h_last = ours(x, h0, starts)

    # Reference: torch.nn.GRU one step at a time, zeroing the hidden state at episode starts.
    h = h0.reshape(1, B * n_agents, hidden)
    expected = []
    for t in range(T):
        h = h * (1 - starts[t]).repeat_interleave(n_agents).reshape(1, -1, 1)
        y, h = ref(x[t].reshape(1, B * n_agents, n_in), h)
        expected.append(y.reshape(B, n_agents, hidden))
    # Each step adds n_in + hidden + 1 = 10 terms of size below 10, and rounding carries over T steps.
    tol = sum_tolerance(terms=T * 10, magnitude=10.0, dtype=F64)
    torch.testing.assert_close(out, torch.stack(expected), **tol)
    torch.testing.assert_close(h_last, h.reshape(B, n_agents, hidden), **tol)
    assert ours(x, h0)[0].shape == (T, B, n_agents, hidden)


def test_count_parameters_matches_formula():
    actor = TinyActor()
    total = count_parameters(actor)
    assert count_parameters(actor, trainable_only=True) == total
    rank = 3
    add_lora(actor, rank=rank)
    shapes = [(6, 8), (8, 24), (8, 24), (8, 2)]  # (in d_l, out k_l) of fc1, GRU W_ih, GRU W_hh, head
    extra_per_agent = sum(rank * (d + k) for d, k in shapes)
    assert count_parameters(actor, trainable_only=True) == N_AGENTS * extra_per_agent
    assert count_parameters(actor) == total + N_AGENTS * extra_per_agent


def test_layer_selection_for_placement_ablation():
    actor = TinyActor()
    add_lora(actor, rank=2, layers=["gru"])
    adapted = sorted(n for n, m in actor.named_modules() if isinstance(m, AgentLinear) and m.lora_A is not None)
    assert adapted == ["gru.hidden_proj", "gru.input_proj"]
    with pytest.raises(ValueError, match="fc9"):
        add_lora(TinyActor(), rank=2, layers=["fc9"])


def test_lora_state_dict_roundtrip_and_mismatch():
    actor = TinyActor()
    add_lora(actor, rank=2)
    with torch.no_grad():
        for p in lora_parameters(actor):
            p.normal_()
    state = lora_state_dict(actor)
    assert set(state) == {"fc1", "gru.input_proj", "gru.hidden_proj", "head"}

    fresh = TinyActor()  # same backbone (same seed-free init is not needed: copy it)
    fresh.load_state_dict({k: v for k, v in actor.state_dict().items() if "lora" not in k}, strict=False)
    load_lora_state_dict(fresh, state)
    x, h0, starts = actor_inputs()
    # Exact: the same weights through the same kernels on the same machine.
    torch.testing.assert_close(fresh(x, h0, starts)[0], actor(x, h0, starts)[0], atol=0, rtol=0)
    assert count_parameters(fresh, trainable_only=True) == count_parameters(actor, trainable_only=True)

    other_rank = TinyActor()
    add_lora(other_rank, rank=3)
    with pytest.raises(ValueError, match="rank mismatch"):
        load_lora_state_dict(other_rank, state)
    partial = TinyActor()
    add_lora(partial, rank=2, layers=["head"])
    with pytest.raises(ValueError, match="layer set mismatch"):
        load_lora_state_dict(partial, state)

    class Wider(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1 = AgentLinear(6, 8, N_AGENTS + 1)

    with pytest.raises(ValueError, match="n_agents=5"):
        load_lora_state_dict(Wider(), {"fc1": state["fc1"]})


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError, match="in_features"):
        AgentLinear(0, 3, 2)
    with pytest.raises(ValueError, match="group_of_agent"):
        AgentLinear(3, 3, 4, n_groups=2)
    with pytest.raises(ValueError, match="group_of_agent"):
        AgentLinear(3, 3, 4, n_groups=2, group_of_agent=[0, 1, 2, 0])
    layer = AgentLinear(5, 3, 4)
    with pytest.raises(ValueError, match="input must have shape"):
        layer(torch.randn(2, 3, 5))
    for rank in (0, -1, 2.5):
        with pytest.raises(ValueError, match="rank"):
            AgentLinear(5, 3, 4).add_lora(rank)
    AgentLinear(5, 3, 4).add_lora(8)  # rank > min(in, out): allowed, a full-rank delta
    with pytest.raises(ValueError, match="alpha"):
        AgentLinear(5, 3, 4).add_lora(2, alpha=-1.0)
    gru = AgentGRU(4, 5, 2)
    with pytest.raises(ValueError, match="h0"):
        gru(torch.randn(3, 2, 2, 4), torch.zeros(2, 2, 4))
    with pytest.raises(ValueError, match="episode_starts"):
        gru(torch.randn(3, 2, 2, 4), torch.zeros(2, 2, 5), torch.zeros(3, 5))


def test_full_rank_delta_can_express_any_per_agent_weight():
    """With rank >= min(in, out) the adapters reach NPS: fit a random per-agent target exactly."""
    layer = AgentLinear(3, 3, 2, bias=False)
    layer.add_lora(3)
    target = torch.randn(2, 3, 3)
    with torch.no_grad():
        layer.lora_A.copy_(torch.eye(3).expand(2, 3, 3))
        layer.lora_B.copy_(target - layer.weight[0])
    # W + (target - W) in float32, 3 terms per entry of size below 3: a few rounding steps at most.
    torch.testing.assert_close(layer.agent_weight(), target, **sum_tolerance(terms=3, magnitude=3.0))
