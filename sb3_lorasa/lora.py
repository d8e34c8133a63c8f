"""Agent-indexed layers with optional per-agent low-rank adapters (the core of LoRASA).

Agents are an explicit tensor axis: every layer takes inputs of shape `(..., n_agents, features)`.
One layer covers every sharing scheme of the paper through an index table `group_of_agent`:

    y[..., i, :] = x[..., i, :] @ W[g(i)].T + b[g(i)]  +  (alpha / r) * (x[..., i, :] @ A[i].T) @ B[i].T

    PS      n_groups = 1                      NPS        n_groups = n_agents
    SePS    n_groups = k clusters             +LoRA      per-agent A_i (r x in), B_i (out x r)

All agents go through one batched matmul. With adapters, the layer forms the per-agent weights
`W[g(i)] + (alpha / r) B_i A_i` inside the forward and does one batched matmul: at the paper's
sizes (hidden 64, rank 8) that is cheaper than two thin matmuls `(x A^T) B^T`
(see benchmarks/lora_forward.py), and autograd still sends gradients only to A and B.

`merge_lora` folds the adapters into plain per-agent weights for inference (paper Algorithm 3).

Two fast paths, both exact:
 - Outside autograd (rollouts, evaluation) a layer forms its per-agent weights once and reuses
   them until a parameter changes: the cache is keyed on the parameters' identities and version
   counters, which every in-place update (`optimizer.step`, `load_state_dict`, `copy_`) bumps.
 - `agents=` runs a layer on a subset of agents: the input holds only those agents' columns, and
   each column gets exactly the weights it gets in the full forward. Agents do not interact in
   the actor, so A2PO's turn of agent i runs forward and backward on agent i's column only.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "AgentLinear",
    "AgentGRU",
    "add_lora",
    "lora_parameters",
    "merge_lora",
    "count_parameters",
    "lora_state_dict",
    "load_lora_state_dict",
    "agent_layers",
]


def _default_groups(n_agents: int, n_groups: int) -> torch.Tensor:
    if n_groups == 1:
        return torch.zeros(n_agents, dtype=torch.long)
    if n_groups == n_agents:
        return torch.arange(n_agents)
    raise ValueError(f"group_of_agent is required when n_groups ({n_groups}) is neither 1 nor n_agents ({n_agents})")


class AgentLinear(nn.Module):
    """A linear layer with one weight per group of agents and optional per-agent LoRA adapters.

    Parameters: `weight (n_groups, out, in)`, `bias (n_groups, out)`; after `add_lora(rank)` also
    `lora_A (n_agents, rank, in)` and `lora_B (n_agents, out, rank)` with `scaling = alpha / rank`.
    `group_of_agent (n_agents,)` is a buffer, so it is saved in the state dict.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        n_agents: int,
        n_groups: int = 1,
        group_of_agent: Sequence[int] | torch.Tensor | None = None,
        bias: bool = True,
    ) -> None:
        super().__init__()
        for arg, value in (
            ("in_features", in_features),
            ("out_features", out_features),
            ("n_agents", n_agents),
            ("n_groups", n_groups),
        ):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"AgentLinear: {arg} must be a positive int, got {value!r}")
        if group_of_agent is None:
            groups = _default_groups(n_agents, n_groups)
        else:
            groups = torch.as_tensor(group_of_agent, dtype=torch.long).flatten()
            if groups.numel() != n_agents:
                raise ValueError(
                    f"AgentLinear: group_of_agent has {groups.numel()} entries, expected n_agents={n_agents}"
                )
            if groups.min() < 0 or groups.max() >= n_groups:
                raise ValueError(
                    f"AgentLinear: group_of_agent values must lie in [0, n_groups={n_groups}), got {groups.tolist()}"
                )
        self.in_features = in_features
        self.out_features = out_features
        self.n_agents = n_agents
        self.n_groups = n_groups
        self.register_buffer("group_of_agent", groups.clone())
        self.weight = nn.Parameter(torch.empty(n_groups, out_features, in_features))
        self.bias = nn.Parameter(torch.empty(n_groups, out_features)) if bias else None
        self.lora_rank = 0
        self.lora_alpha = 0.0
        self.lora_A: nn.Parameter | None = None
        self.lora_B: nn.Parameter | None = None
        self._cache: tuple | None = None  # (key, tensors, params) of the last no-grad call
        self.reset_parameters()
        self._refresh_identity()
        self.register_load_state_dict_post_hook(lambda module, incompatible: module._refresh_identity())

    def __getstate__(self) -> dict:
        # The cache is not state: copies (merge_lora's deepcopy) and pickles leave it out. It may hold
        # views of a parameter made in inference mode, which torch forbids touching once the
        # optimiser has changed the parameter.
        return {**super().__getstate__(), "_cache": None}

    def _refresh_identity(self) -> None:
        """Note whether agent i uses group i, so the forward can skip gathering `weight[group_of_agent]`."""
        self.identity_groups = bool(torch.equal(self.group_of_agent.cpu(), torch.arange(self.n_agents)))

    def reset_parameters(self) -> None:
        """The same initialisation as `torch.nn.Linear`, for each group."""
        for g in range(self.n_groups):
            nn.init.kaiming_uniform_(self.weight.data[g], a=math.sqrt(5))
        if self.bias is not None:
            bound = 1.0 / math.sqrt(self.in_features)
            nn.init.uniform_(self.bias, -bound, bound)

    @property
    def scaling(self) -> float:
        return self.lora_alpha / self.lora_rank if self.lora_rank else 0.0

    def add_lora(self, rank: int, alpha: float | None = None) -> None:
        """Add per-agent adapters of rank `rank`; the output is unchanged (B starts at zero).

        Any positive rank is allowed. For `rank >= min(in, out)` the delta `B_i A_i` can be any
        `out x in` matrix: a full-rank delta, as expressive as a separate layer per agent (NPS).
        This happens on narrow layers such as a 2-action head at the paper's rank 8; the layer
        still holds `rank * (in + out)` adapter parameters per agent, as the paper counts them.
        """
        if self.lora_A is not None:
            raise ValueError("AgentLinear.add_lora: this layer already has adapters")
        if not isinstance(rank, int) or isinstance(rank, bool) or rank < 1:
            raise ValueError(f"AgentLinear.add_lora: rank must be a positive int, got {rank!r}")
        alpha = float(rank if alpha is None else alpha)
        if not math.isfinite(alpha) or alpha <= 0:
            raise ValueError(f"AgentLinear.add_lora: alpha must be a positive number, got {alpha!r}")
        device, dtype = self.weight.device, self.weight.dtype
        lora_A = torch.empty(self.n_agents, rank, self.in_features, device=device, dtype=dtype)
        for i in range(self.n_agents):
            nn.init.kaiming_uniform_(lora_A[i], a=math.sqrt(5))
        self.lora_A = nn.Parameter(lora_A)
        self.lora_B = nn.Parameter(torch.zeros(self.n_agents, self.out_features, rank, device=device, dtype=dtype))
        self.lora_rank = rank
        self.lora_alpha = alpha

    def delta_weight(self) -> torch.Tensor:
        """The per-agent low-rank deltas `(alpha / r) B_i A_i`, shape `(n_agents, out, in)`."""
        if self.lora_A is None:
            return torch.zeros(
                self.n_agents, self.out_features, self.in_features, device=self.weight.device, dtype=self.weight.dtype
            )
        return self.scaling * torch.bmm(self.lora_B, self.lora_A)

    def agent_weight(self, agents: torch.Tensor | None = None) -> torch.Tensor:
        """The weight each agent (of `agents`, default all) effectively uses, shape `(n, out, in)`."""
        n = self.n_agents if agents is None else len(agents)
        if self.n_groups == 1:  # a broadcast view is cheaper than gathering N copies
            base = self.weight[0].expand(n, -1, -1)
        elif self.identity_groups:
            base = self.weight if agents is None else self.weight[agents]
        else:
            base = self.weight[self.group_of_agent if agents is None else self.group_of_agent[agents]]
        if self.lora_A is None:
            return base
        lora_A, lora_B = (self.lora_A, self.lora_B) if agents is None else (self.lora_A[agents], self.lora_B[agents])
        return torch.baddbmm(base, lora_B, lora_A, alpha=self.scaling)  # W[g(i)] + s B_i A_i

    def agent_bias(self, agents: torch.Tensor | None = None) -> torch.Tensor | None:
        if self.bias is None:
            return None
        n = self.n_agents if agents is None else len(agents)
        if self.n_groups == 1:
            return self.bias[0].expand(n, -1)
        if self.identity_groups:
            return self.bias if agents is None else self.bias[agents]
        return self.bias[self.group_of_agent if agents is None else self.group_of_agent[agents]]

    def effective_params(self, agents: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """`(weight, bias)` to apply with `apply_agent_linear`; shared layers keep a 2-D weight.

        A recurrent layer calls this once per sequence rather than once per time step. Outside
        autograd the result for all agents is cached until a parameter changes (see the module
        docstring), so a rollout forms `W + s B A` once, not at every step.
        """
        if self.n_groups == 1 and self.lora_A is None:
            return self.weight[0], None if self.bias is None else self.bias[0]
        if agents is not None or torch.is_grad_enabled():
            return self.agent_weight(agents), self.agent_bias(agents)
        return self._cached()[:2]

    def agent_major_params(self, agents: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """`(weight, bias)` to apply with `apply_agent_major`: a shared layer's `(out, in)` and `(out,)`;
        per-agent weights as transposed views `(n, in, out)` and `(n, 1, out)`, cached like `effective_params`."""
        if not self.per_agent:
            return self.effective_params()
        if agents is None and not torch.is_grad_enabled():
            return self._cached()[2:]
        weight, bias = self.agent_weight(agents), self.agent_bias(agents)
        return weight.transpose(1, 2), None if bias is None else bias.unsqueeze(1)

    def _cached(self) -> tuple:
        """`(weight, bias, weight (N, in, out), bias (N, 1, out))` of all agents, outside autograd."""
        params = self._parameters  # not nn.Module's __getattr__: this runs for every layer at every rollout step
        own = (params["weight"], params.get("bias"), params.get("lora_A"), params.get("lora_B"), self.group_of_agent)
        key = [self.lora_alpha, torch.is_inference_mode_enabled()]
        for t in own:
            if t is not None:
                if t.is_inference():  # no version counters to key on
                    return self._all_agent_params()
                key += (id(t), t._version)  # the cache holds `own`, so no other tensor can take these ids
        key = tuple(key)
        cache = self._cache
        if cache is None or cache[0] != key:
            cache = self._cache = (key, own, self._all_agent_params())
        return cache[2]

    def _all_agent_params(self) -> tuple:
        weight, bias = self.agent_weight(), self.agent_bias()
        return weight, bias, weight.transpose(1, 2), None if bias is None else bias.unsqueeze(1)

    @property
    def per_agent(self) -> bool:
        """Whether agents use different weights (a 3-D effective weight), so the forward is a bmm."""
        return self.n_groups > 1 or self.lora_A is not None

    def forward(self, x: torch.Tensor, agents: torch.Tensor | None = None, agent_major: bool = False) -> torch.Tensor:
        """`x (..., n_agents, in)`, or `(..., len(agents), in)` holding the columns of `agents` only.

        `agent_major`: `x` is `(n_agents, ..., in)` instead, and so is the output; per-agent weights
        then need no transposes (the same values, tests/test_fast_paths.py).
        """
        n = self.n_agents if agents is None else len(agents)
        if x.dim() < 2 or x.shape[0 if agent_major else -2] != n or x.shape[-1] != self.in_features:
            layout = f"({n} agents, ..., " if agent_major else f"(..., {n} agents, "
            raise ValueError(
                f"AgentLinear: input must have shape {layout}in_features={self.in_features}), got {tuple(x.shape)}"
            )
        if agent_major:
            return apply_agent_major(x, *self.agent_major_params(agents))
        return apply_agent_linear(x, *self.effective_params(agents))

    def extra_repr(self) -> str:
        text = (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"n_agents={self.n_agents}, n_groups={self.n_groups}, bias={self.bias is not None}"
        )
        if self.lora_A is not None:
            text += f", lora_rank={self.lora_rank}, lora_alpha={self.lora_alpha:g}"
        return text


def apply_agent_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """`x (..., N, in)` through a shared `weight (out, in)` or per-agent `weight (N, out, in)`."""
    if weight.dim() == 2:
        return F.linear(x, weight, bias)
    n_agents, out_features, in_features = weight.shape
    lead = x.shape[:-2]
    rows = x.reshape(-1, n_agents, in_features).transpose(0, 1)  # (N, M, in)
    if bias is None:
        y = torch.bmm(rows, weight.transpose(1, 2))
    else:
        y = torch.baddbmm(bias.unsqueeze(1), rows, weight.transpose(1, 2))  # (N, M, out)
    y = y.transpose(0, 1)
    return y.reshape(*lead, n_agents, out_features)


def apply_agent_major(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Agent-major `x (N, ..., in)` through `AgentLinear.agent_major_params`: a shared `weight (out, in)`,
    or per-agent `weight (N, in, out)` (transposed) and `bias (N, 1, out)` in one bmm, without transposes."""
    if weight.dim() == 2:
        return F.linear(x, weight, bias)
    rows = x.reshape(weight.shape[0], -1, weight.shape[1])  # (N, M, in)
    y = torch.bmm(rows, weight) if bias is None else torch.baddbmm(bias, rows, weight)
    return y.reshape(*x.shape[:-1], weight.shape[2])


class AgentGRU(nn.Module):
    """A GRU (gates r, z, n as in `torch.nn.GRU`) built from two `AgentLinear` projections.

    `input_proj`: input -> 3*hidden (all T steps at once), `hidden_proj`: hidden -> 3*hidden (the
    only part that loops over time). Both can be grouped and adapted like any other layer.
    """

    def __init__(
        self,
        input_size: int,
        hidden_size: int,
        n_agents: int,
        n_groups: int = 1,
        group_of_agent: Sequence[int] | torch.Tensor | None = None,
        bias: bool = True,
    ) -> None:
        super().__init__()
        self.input_size = input_size
        self.hidden_size = hidden_size
        self.n_agents = n_agents
        self.input_proj = AgentLinear(input_size, 3 * hidden_size, n_agents, n_groups, group_of_agent, bias)
        self.hidden_proj = AgentLinear(hidden_size, 3 * hidden_size, n_agents, n_groups, group_of_agent, bias)
        bound = 1.0 / math.sqrt(hidden_size)  # torch.nn.GRU's initialisation
        for proj in (self.input_proj, self.hidden_proj):
            nn.init.uniform_(proj.weight, -bound, bound)
            if proj.bias is not None:
                nn.init.uniform_(proj.bias, -bound, bound)

    def forward(
        self,
        x: torch.Tensor,
        h0: torch.Tensor,
        episode_starts: torch.Tensor | None = None,
        agents: torch.Tensor | None = None,
        agent_major: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run over a sequence.

        x: `(T, B, N, input)`; h0: `(B, N, hidden)`; episode_starts: `(T, B)` or `(T, B, N)`, 1 where
        the hidden state is reset to zero *before* step t. Returns `(outputs (T, B, N, hidden), h_T)`.
        With `agents`, N is `len(agents)` and the columns are those agents'. With `agent_major`, x,
        h0 and both results have the agent axis first: `(N, T, B, input)`, `(N, B, hidden)`.
        """
        n = self.n_agents if agents is None else len(agents)
        T, B = x.shape[1:3] if agent_major else x.shape[:2]
        if x.dim() != 4 or x.shape[:3] != ((n, T, B) if agent_major else (T, B, n)) or x.shape[3] != self.input_size:
            layout = f"({n} agents, T, B, " if agent_major else f"(T, B, {n} agents, "
            raise ValueError(f"AgentGRU: x must have shape {layout}input_size={self.input_size}), got {tuple(x.shape)}")
        h_shape = (n, B, self.hidden_size) if agent_major else (B, n, self.hidden_size)
        if h0.shape != h_shape:
            raise ValueError(f"AgentGRU: h0 must have shape {h_shape}, got {tuple(h0.shape)}")
        steps_keep = None
        if episode_starts is not None:
            if episode_starts.shape not in ((T, B), (T, B, n)):
                shapes, got = f"{(T, B)} or {(T, B, n)}", tuple(episode_starts.shape)
                raise ValueError(f"AgentGRU: episode_starts must have shape {shapes}, got {got}")
            keep = 1.0 - episode_starts.to(x.dtype)
            keep = keep.reshape(T, B, -1, 1)  # broadcast over agents and hidden units
            steps_keep = keep.permute(2, 0, 1, 3).unbind(1) if agent_major else keep.unbind(0)

        # unbind, not gates_x[t]: the backward of T selects would write T zero-filled copies of gates_x
        gates_x = self.input_proj(x, agents, agent_major).unbind(1 if agent_major else 0)
        if agent_major:
            weight, bias, apply = *self.hidden_proj.agent_major_params(agents), apply_agent_major
        else:
            weight, bias, apply = *self.hidden_proj.effective_params(agents), apply_agent_linear
        two = 2 * self.hidden_size
        h = h0
        outputs = []
        for t, gx in enumerate(gates_x):
            if steps_keep is not None:
                h = h * steps_keep[t]
            gh = apply(h, weight, bias)
            r, z = torch.sigmoid(gx[..., :two] + gh[..., :two]).chunk(2, dim=-1)  # gates r and z in one op
            n = torch.tanh(gx[..., two:] + r * gh[..., two:])
            h = (1.0 - z) * n + z * h
            outputs.append(h)
        return torch.stack(outputs, 1 if agent_major else 0), h


def agent_layers(module: nn.Module) -> dict[str, AgentLinear]:
    """All `AgentLinear` layers of `module` by qualified name (GRU projections included)."""
    return {name: m for name, m in module.named_modules() if isinstance(m, AgentLinear)}


def _select(layers: dict[str, AgentLinear], names: Iterable[str] | None) -> dict[str, AgentLinear]:
    """Layers whose name equals a requested name or lies under it (`"gru"` selects both projections)."""
    if names is None:
        return layers
    names = list(names)
    chosen = {}
    for wanted in names:
        hits = {n: m for n, m in layers.items() if n == wanted or n.startswith(wanted + ".")}
        if not hits:
            raise ValueError(f"layers: no agent-indexed layer named {wanted!r}; available: {', '.join(layers)}")
        chosen.update(hits)
    return {n: m for n, m in layers.items() if n in chosen}


def add_lora(
    module: nn.Module, rank: int, alpha: float | None = None, layers: Iterable[str] | None = None
) -> nn.Module:
    """Phase 2 of LoRASA: freeze every parameter of `module`, then add trainable per-agent adapters.

    `layers` picks layers by name (default: every agent-indexed layer). Returns `module`.
    """
    targets = _select(agent_layers(module), layers)
    if not targets:
        raise ValueError("add_lora: the module has no AgentLinear / AgentGRU layers")
    for p in module.parameters():
        p.requires_grad_(False)
    for layer in targets.values():
        layer.add_lora(rank, alpha)
    return module


def lora_parameters(module: nn.Module) -> list[nn.Parameter]:
    """The adapter parameters (`lora_A`, `lora_B` of every adapted layer)."""
    return [
        p for layer in agent_layers(module).values() if layer.lora_A is not None for p in (layer.lora_A, layer.lora_B)
    ]


def merge_lora(module: nn.Module) -> nn.Module:
    """A copy of `module` with each adapted layer replaced by plain per-agent weights (Algorithm 3).

    The merged layers have `n_groups = n_agents` and no adapters; outputs equal the unmerged module's.
    """
    merged = copy.deepcopy(module)
    for layer in agent_layers(merged).values():
        if layer.lora_A is None:
            continue
        with torch.no_grad():
            weight = layer.agent_weight().clone()
            bias = layer.agent_bias()
        layer.weight = nn.Parameter(weight, requires_grad=False)
        if bias is not None:
            layer.bias = nn.Parameter(bias.clone(), requires_grad=False)
        layer.n_groups = layer.n_agents
        layer.group_of_agent = torch.arange(layer.n_agents, device=weight.device)
        layer._refresh_identity()
        layer.lora_A = layer.lora_B = None
        layer.lora_rank, layer.lora_alpha = 0, 0.0
    return merged


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter elements (only those with `requires_grad` if `trainable_only`)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def lora_state_dict(module: nn.Module) -> dict[str, dict]:
    """Adapters only: `{layer name: {"lora_A", "lora_B", "alpha"}}`, a small file to ship beside the backbone."""
    return {
        name: {
            "lora_A": layer.lora_A.detach().clone(),
            "lora_B": layer.lora_B.detach().clone(),
            "alpha": layer.lora_alpha,
        }
        for name, layer in agent_layers(module).items()
        if layer.lora_A is not None
    }


def load_lora_state_dict(module: nn.Module, state: dict[str, dict]) -> nn.Module:
    """Load adapters saved by `lora_state_dict`. Layers without adapters get them (frozen backbone).

    The saved layer set, agent count and ranks must match the module; a mismatch raises
    `ValueError` naming it. Returns `module`.
    """
    layers = agent_layers(module)
    adapted = {n for n, layer in layers.items() if layer.lora_A is not None}
    unknown = sorted(set(state) - set(layers))
    if unknown:
        raise ValueError(f"load_lora_state_dict: saved adapters for layers the module does not have: {unknown}")
    if adapted and adapted != set(state):
        raise ValueError(
            f"load_lora_state_dict: layer set mismatch: module has adapters on {sorted(adapted)}, "
            f"file has {sorted(state)}"
        )
    for name, entry in state.items():
        layer, A, B = layers[name], entry["lora_A"], entry["lora_B"]
        expected_A = (layer.n_agents, A.shape[1], layer.in_features)
        expected_B = (layer.n_agents, layer.out_features, A.shape[1])
        if tuple(A.shape) != expected_A or tuple(B.shape) != expected_B:
            raise ValueError(
                f"load_lora_state_dict: layer {name!r}: saved lora_A {tuple(A.shape)} / lora_B {tuple(B.shape)} "
                f"do not fit (n_agents={layer.n_agents}, in={layer.in_features}, out={layer.out_features})"
            )
        if layer.lora_A is not None and layer.lora_rank != A.shape[1]:
            raise ValueError(
                f"load_lora_state_dict: layer {name!r}: rank mismatch (module {layer.lora_rank}, file {A.shape[1]})"
            )
    if not adapted:
        for p in module.parameters():
            p.requires_grad_(False)
    for name, entry in state.items():
        layer = layers[name]
        if layer.lora_A is None:
            layer.add_lora(int(entry["lora_A"].shape[1]), entry["alpha"])
        with torch.no_grad():
            layer.lora_A.copy_(entry["lora_A"])
            layer.lora_B.copy_(entry["lora_B"])
        layer.lora_alpha = float(entry["alpha"])
    return module
