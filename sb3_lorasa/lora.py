"""Agent-indexed layers with optional per-agent low-rank adapters (the core of LoRASA).

Agents are an explicit tensor axis: every layer takes inputs of shape `(..., n_agents, features)`.
One layer covers every sharing scheme of the paper through an index table `group_of_agent`:

    y[..., i, :] = x[..., i, :] @ W[g(i)].T + b[g(i)]  +  (alpha / r) * (x[..., i, :] @ A[i].T) @ B[i].T

    PS      n_groups = 1                      NPS        n_groups = n_agents
    SePS    n_groups = k clusters             +LoRA      per-agent A_i (r x in), B_i (out x r)

Two initialisations give B_i A_i = 0 at the switch, so the policy starts unchanged: "peft" (A_i
random, B_i = 0, as loralib and PEFT) and "authors" (A_i = 0, B_i ~ U(+-1/sqrt(r)), as the
paper's code). On a narrow layer, where r >= min(in, out), a rank-r product can already express any
delta while storing more numbers than the delta itself; there a layer can instead hold a full-rank,
zero-initialised delta D_i (out x in) with scaling 1, as the authors' code does (`full_rank=True`),
whose Adam steps move W + D_i exactly as the same steps would move W.

All agents go through one batched matmul. With adapters, the layer forms the per-agent weights
`W[g(i)] + (alpha / r) B_i A_i` inside the forward and does one batched matmul: at the paper's
sizes (hidden 64, rank 8) that is cheaper than two thin matmuls `(x A^T) B^T`
(see benchmarks/lora_forward.py), and autograd still sends gradients only to A and B.

`merge_lora` folds the adapters into plain per-agent weights for inference (paper Algorithm 3).

Beyond the paper (`--lora-bias`, docs/phase2.md): `add_lora(..., bias=True)` also gives each adapted
layer a per-agent, zero-initialised bias delta `lora_bias (n_agents, out)`, so agent i uses
`b[g(i)] + lora_bias[i]`, and each `AgentLayerNorm` per-agent deltas on its affine parameters.
`add_lora(..., svd=True)` (`--lora-target-rank`, sb3_lorasa/adaptive_rank.py) gives every layer with
r < min(in, out) an adapter in SVD form, `(alpha / r) P_i diag(s_i * m_i) Q_i` (AdaLoRA): it is the
product B A with the singular values `lora_s (n_agents, r)` between them (P_i = B_i, Q_i = A_i) and a
0/1 mask `lora_mask` that prunes them.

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
    "LORA_INITS",
    "AgentLinear",
    "AgentGRU",
    "AgentLayerNorm",
    "adapter_pair",
    "add_lora",
    "lora_parameters",
    "merge_lora",
    "count_parameters",
    "lora_state_dict",
    "load_lora_state_dict",
    "agent_layers",
    "agent_norms",
    "narrow_layers",
]

LORA_INITS = ("peft", "authors")


def adapter_pair(
    n_agents: int, in_features: int, out_features: int, rank: int, init: str, device=None, dtype=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """`(A (n_agents, rank, in), B (n_agents, out, rank))` with B A = 0: "peft" draws A from `nn.Linear`'s
    kaiming-uniform, U(+-1/sqrt(in)), and sets B = 0; "authors" sets A = 0 and draws B with fan-in r."""
    lora_A = torch.zeros(n_agents, rank, in_features, device=device, dtype=dtype)
    lora_B = torch.zeros(n_agents, out_features, rank, device=device, dtype=dtype)
    for i in range(n_agents):  # kaiming-uniform(a = sqrt(5)) bounds by the fan-in: in for A, r for B
        nn.init.kaiming_uniform_(lora_A[i] if init == "peft" else lora_B[i], a=math.sqrt(5))
    return lora_A, lora_B


def _default_groups(n_agents: int, n_groups: int) -> torch.Tensor:
    if n_groups == 1:
        return torch.zeros(n_agents, dtype=torch.long)
    if n_groups == n_agents:
        return torch.arange(n_agents)
    raise ValueError(f"group_of_agent is required when n_groups ({n_groups}) is neither 1 nor n_agents ({n_agents})")


class AgentLinear(nn.Module):
    """A linear layer with one weight per group of agents and optional per-agent LoRA adapters.

    Parameters: `weight (n_groups, out, in)`, `bias (n_groups, out)`; after `add_lora(rank)` also
    `lora_A (n_agents, rank, in)` and `lora_B (n_agents, out, rank)` with `scaling = alpha / rank`,
    or after `add_lora(rank, full_rank=True)` a full-rank `lora_delta (n_agents, out, in)`, scaling 1;
    after `add_bias_delta()` a per-agent bias delta `lora_bias (n_agents, out)`; after
    `add_lora(rank, svd=True)` also the singular values `lora_s (n_agents, rank)` and the buffers
    `lora_mask` (bool), `lora_importance`, `lora_uncertainty (n_agents, rank)` (sb3_lorasa/adaptive_rank.py).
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
        self.lora_delta: nn.Parameter | None = None
        self.lora_bias: nn.Parameter | None = None
        self.lora_s: nn.Parameter | None = None  # the SVD form's singular values (--lora-target-rank)
        for name in ("lora_mask", "lora_importance", "lora_uncertainty"):  # its mask and importance state
            self.register_buffer(name, None)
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
        if self.lora_delta is not None:
            return 1.0
        return self.lora_alpha / self.lora_rank if self.lora_rank else 0.0

    @property
    def adapted(self) -> bool:
        """Whether the layer has per-agent adapters (a low-rank product, a full-rank delta, a bias delta)."""
        return self.lora_A is not None or self.lora_delta is not None or self.lora_bias is not None

    def add_lora(
        self, rank: int, alpha: float | None = None, init: str = "peft", full_rank: bool = False, svd: bool = False
    ) -> None:
        """Add per-agent adapters of rank `rank`; the output is unchanged (B A = 0 at the start).

        `init`: "peft" draws A from `nn.Linear`'s kaiming-uniform, U(+-1/sqrt(in)), and sets B = 0;
        "authors" sets A = 0 and draws B from the same rule with fan-in r, U(+-1/sqrt(r)).
        Any positive rank is allowed. For `rank >= min(in, out)` the product `B_i A_i` can be any
        `out x in` matrix, as expressive as a separate layer per agent (NPS), while it stores
        `rank * (in + out)` numbers per agent, as the paper counts them. `full_rank=True` instead
        trains that delta itself, `lora_delta (n_agents, out, in)`, zero at the start, with scaling 1
        (the authors' code on such narrow layers); `rank` and `alpha` then play no part.

        `svd=True` (AdaLoRA's SVD form, `--lora-target-rank`; needs `rank < min(in, out)`): agent i's
        delta is `(alpha / r) P_i diag(s_i * m_i) Q_i` with P_i = `lora_B[i]` (out x r, orthonormal
        columns), Q_i = `lora_A[i]` (r x in, orthonormal rows), both drawn with `nn.init.orthogonal_`,
        and s_i = `lora_s[i]` = 0, so the delta starts at zero while the gradient of each s_k,
        `p_k^T G q_k`, does not; the mask m_i (`lora_mask`) starts all ones. `init` plays no part.
        """
        if self.lora_A is not None or self.lora_delta is not None:
            raise ValueError("AgentLinear.add_lora: this layer already has adapters")
        if not isinstance(rank, int) or isinstance(rank, bool) or rank < 1:
            raise ValueError(f"AgentLinear.add_lora: rank must be a positive int, got {rank!r}")
        if init not in LORA_INITS:
            raise ValueError(f"AgentLinear.add_lora: init must be one of {', '.join(LORA_INITS)}, got {init!r}")
        device, dtype = self.weight.device, self.weight.dtype
        if full_rank:
            shape = (self.n_agents, self.out_features, self.in_features)
            self.lora_delta = nn.Parameter(torch.zeros(shape, device=device, dtype=dtype))
            return
        alpha = float(rank if alpha is None else alpha)
        if not math.isfinite(alpha) or alpha <= 0:
            raise ValueError(f"AgentLinear.add_lora: alpha must be a positive number, got {alpha!r}")
        if svd:
            if rank >= min(self.in_features, self.out_features):
                raise ValueError(f"AgentLinear.add_lora: the SVD form needs rank < min(in, out), got rank {rank} "
                                 f"on a {self.out_features} x {self.in_features} layer")
            lora_A = torch.empty(self.n_agents, rank, self.in_features, device=device, dtype=dtype)
            lora_B = torch.empty(self.n_agents, self.out_features, rank, device=device, dtype=dtype)
            for i in range(self.n_agents):  # orthonormal rows of Q_i, orthonormal columns of P_i
                nn.init.orthogonal_(lora_A[i])
                nn.init.orthogonal_(lora_B[i])
            self.lora_s = nn.Parameter(torch.zeros(self.n_agents, rank, device=device, dtype=dtype))
            self.lora_mask = torch.ones(self.n_agents, rank, dtype=torch.bool, device=device)
            self.lora_importance = torch.zeros(self.n_agents, rank, device=device, dtype=dtype)
            self.lora_uncertainty = torch.zeros(self.n_agents, rank, device=device, dtype=dtype)
        else:
            lora_A, lora_B = adapter_pair(self.n_agents, self.in_features, self.out_features, rank, init, device, dtype)
        self.lora_A, self.lora_B = nn.Parameter(lora_A), nn.Parameter(lora_B)
        self.lora_rank = rank
        self.lora_alpha = alpha

    def add_bias_delta(self) -> None:
        """`--lora-bias`: a per-agent bias delta `lora_bias (n_agents, out)`, zero at the start."""
        if self.bias is None:
            raise ValueError("AgentLinear.add_bias_delta: this layer has no bias")
        if self.lora_bias is not None:
            raise ValueError("AgentLinear.add_bias_delta: this layer already has a bias delta")
        self.lora_bias = nn.Parameter(torch.zeros(self.n_agents, self.out_features, device=self.bias.device,
                                                  dtype=self.bias.dtype))

    def singular_values(self, agents: torch.Tensor | None = None) -> torch.Tensor:
        """The SVD form's kept singular values `s_i * m_i`, `(n_agents or len(agents), rank)`: a pruned
        value counts as zero, and its gradient is zero."""
        s, mask = (self.lora_s, self.lora_mask) if agents is None else (self.lora_s[agents], self.lora_mask[agents])
        return s * mask

    def delta_weight(self) -> torch.Tensor:
        """The per-agent deltas `(alpha / r) B_i A_i` (or the full-rank `D_i`, or the SVD form's
        `(alpha / r) P_i diag(s_i * m_i) Q_i`), shape `(n_agents, out, in)`."""
        if self.lora_delta is not None:
            return self.lora_delta
        if self.lora_A is None:
            return torch.zeros(
                self.n_agents, self.out_features, self.in_features, device=self.weight.device, dtype=self.weight.dtype
            )
        if self.lora_s is not None:  # P diag(s m) Q: scale P's columns by the kept singular values
            return self.scaling * torch.bmm(self.lora_B * self.singular_values().unsqueeze(1), self.lora_A)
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
        if self.lora_delta is not None:  # W[g(i)] + D_i
            return base + (self.lora_delta if agents is None else self.lora_delta[agents])
        if self.lora_A is None:
            return base
        lora_A, lora_B = (self.lora_A, self.lora_B) if agents is None else (self.lora_A[agents], self.lora_B[agents])
        if self.lora_s is not None:  # the SVD form: P_i diag(s_i m_i) Q_i
            lora_B = lora_B * self.singular_values(agents).unsqueeze(1)
        return torch.baddbmm(base, lora_B, lora_A, alpha=self.scaling)  # W[g(i)] + s B_i A_i

    def agent_bias(self, agents: torch.Tensor | None = None) -> torch.Tensor | None:
        if self.bias is None:
            return None
        n = self.n_agents if agents is None else len(agents)
        if self.n_groups == 1:
            base = self.bias[0].expand(n, -1)
        elif self.identity_groups:
            base = self.bias if agents is None else self.bias[agents]
        else:
            base = self.bias[self.group_of_agent if agents is None else self.group_of_agent[agents]]
        if self.lora_bias is None:
            return base
        return base + (self.lora_bias if agents is None else self.lora_bias[agents])  # b[g(i)] + lora_bias_i

    def effective_params(self, agents: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """`(weight, bias)` to apply with `apply_agent_linear`; shared layers keep a 2-D weight.

        A recurrent layer calls this once per sequence rather than once per time step. Outside
        autograd the result for all agents is cached until a parameter changes (see the module
        docstring), so a rollout forms `W + s B A` once, not at every step.
        """
        if self.n_groups == 1 and not self.adapted:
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
        names = ("weight", "bias", "lora_A", "lora_B", "lora_delta", "lora_bias", "lora_s")
        own = (*(params.get(name) for name in names), self.group_of_agent, self.lora_mask)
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
        return self.n_groups > 1 or self.adapted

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
        if self.lora_s is not None:
            text += ", lora_svd=True"
        if self.lora_delta is not None:
            text += ", lora_full_rank=True"
        if self.lora_bias is not None:
            text += ", lora_bias=True"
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


class AgentLayerNorm(nn.LayerNorm):
    """`nn.LayerNorm` over the last axis of `(..., n_agents, features)` whose affine parameters can take
    per-agent deltas (`--lora-bias`): agent i uses `(weight + lora_weight[i], bias + lora_bias[i])`.

    Without deltas it is `nn.LayerNorm` itself (the same state dict and the same arithmetic). After
    `add_lora()` the deltas `lora_weight`, `lora_bias (n_agents, features)` start at zero; `merge_lora`
    turns `weight` and `bias` into per-agent `(n_agents, features)` parameters.
    """

    def __init__(self, features: int, n_agents: int) -> None:
        super().__init__(features)
        self.n_agents = n_agents
        self.lora_weight: nn.Parameter | None = None
        self.lora_bias: nn.Parameter | None = None

    @property
    def adapted(self) -> bool:
        return self.lora_weight is not None

    def add_lora(self) -> None:
        if self.adapted or self.weight.dim() != 1:
            raise ValueError("AgentLayerNorm.add_lora: this norm already has per-agent affine parameters")
        shape, device, dtype = (self.n_agents, *self.normalized_shape), self.weight.device, self.weight.dtype
        self.lora_weight = nn.Parameter(torch.zeros(shape, device=device, dtype=dtype))
        self.lora_bias = nn.Parameter(torch.zeros(shape, device=device, dtype=dtype))

    def agent_affine(self, agents: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Each agent's `(weight, bias)`, `(n_agents or len(agents), features)` each."""
        weight, bias = self.weight, self.bias
        if self.adapted:
            weight, bias = weight + self.lora_weight, bias + self.lora_bias
        if weight.dim() == 1:
            weight, bias = weight.expand(self.n_agents, -1), bias.expand(self.n_agents, -1)
        return (weight, bias) if agents is None else (weight[agents], bias[agents])

    def forward(self, x: torch.Tensor, agents: torch.Tensor | None = None, agent_major: bool = False) -> torch.Tensor:
        """`x (..., n, features)`, or `(n, ..., features)` with `agent_major`; n is n_agents or len(agents)."""
        if not self.adapted and self.weight.dim() == 1:
            return super().forward(x)
        weight, bias = self.agent_affine(agents)
        if agent_major:  # (n, features) -> (n, 1, ..., 1, features)
            weight, bias = (t.reshape(len(t), *[1] * (x.dim() - 2), t.shape[-1]) for t in (weight, bias))
        return F.layer_norm(x, self.normalized_shape, None, None, self.eps) * weight + bias


def agent_norms(module: nn.Module) -> dict[str, AgentLayerNorm]:
    """All `AgentLayerNorm` layers of `module` by qualified name."""
    return {name: m for name, m in module.named_modules() if isinstance(m, AgentLayerNorm)}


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


def narrow_layers(module: nn.Module, rank: int, layers: Iterable[str] | None = None) -> list[str]:
    """Names of the (selected) layers where `rank >= min(in, out)`: there a rank-r product stores more
    numbers than the full `out x in` delta it can express (the std parameter, a 2-3 action mean head)."""
    return [
        name
        for name, layer in _select(agent_layers(module), layers).items()
        if rank >= min(layer.in_features, layer.out_features)
    ]


def add_lora(
    module: nn.Module,
    rank: int,
    alpha: float | None = None,
    layers: Iterable[str] | None = None,
    init: str = "peft",
    full_rank: Iterable[str] = (),
    bias: bool = False,
    svd: bool = False,
) -> nn.Module:
    """Phase 2 of LoRASA: freeze every parameter of `module`, then add trainable per-agent adapters.

    `layers` picks layers by name (default: every agent-indexed layer); `init` is the adapters'
    initialisation (`AgentLinear.add_lora`); the layers named in `full_rank` (a subset of `layers`)
    get a full-rank, zero-initialised delta instead of a rank-r product. `bias` (`--lora-bias`, beyond
    the paper) also adds zero-initialised per-agent deltas on the biases of those layers and on the
    affine parameters of every `AgentLayerNorm`. `svd` (`--lora-target-rank`, beyond the paper) gives
    every other layer with `rank < min(in, out)` an adapter in SVD form (`AgentLinear.add_lora(svd=True)`);
    a narrow layer keeps its full-rank delta or rank-r product. Returns `module`.
    """
    targets = _select(agent_layers(module), layers)
    if not targets:
        raise ValueError("add_lora: the module has no AgentLinear / AgentGRU layers")
    full = set(_select(targets, full_rank)) if full_rank else set()
    for p in module.parameters():
        p.requires_grad_(False)
    for name, layer in targets.items():
        wide = rank < min(layer.in_features, layer.out_features)
        layer.add_lora(rank, alpha, init, full_rank=name in full, svd=svd and wide and name not in full)
        if bias and layer.bias is not None:
            layer.add_bias_delta()
    if bias:
        for norm in agent_norms(module).values():
            norm.add_lora()
    return module


def lora_parameters(module: nn.Module) -> list[nn.Parameter]:
    """The adapter parameters (`lora_A`, `lora_B` or `lora_delta`, `lora_bias` and the SVD form's `lora_s`,
    of every adapted layer, then the affine deltas of every adapted `AgentLayerNorm`)."""
    params = []
    for layer in agent_layers(module).values():
        own = (layer.lora_A, layer.lora_B, layer.lora_delta, layer.lora_bias, layer.lora_s)
        params += [p for p in own if p is not None]
    for norm in agent_norms(module).values():
        params += [p for p in (norm.lora_weight, norm.lora_bias) if p is not None]
    return params


def merge_lora(module: nn.Module) -> nn.Module:
    """A copy of `module` with each adapted layer replaced by plain per-agent weights (Algorithm 3).

    The merged layers have `n_groups = n_agents` and no adapters; outputs equal the unmerged module's.
    """
    merged = copy.deepcopy(module)
    for layer in agent_layers(merged).values():
        if not layer.adapted:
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
        layer.lora_A = layer.lora_B = layer.lora_delta = layer.lora_bias = layer.lora_s = None
        layer.lora_mask = layer.lora_importance = layer.lora_uncertainty = None
        layer.lora_rank, layer.lora_alpha = 0, 0.0
    for norm in agent_norms(merged).values():
        if not norm.adapted:
            continue
        with torch.no_grad():
            weight, bias = (t.clone() for t in norm.agent_affine())
        norm.weight, norm.bias = nn.Parameter(weight, requires_grad=False), nn.Parameter(bias, requires_grad=False)
        norm.lora_weight = norm.lora_bias = None
    return merged


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter elements (only those with `requires_grad` if `trainable_only`)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def lora_state_dict(module: nn.Module) -> dict[str, dict]:
    """Adapters only, a small file to ship beside the backbone: `{layer name: {"lora_A", "lora_B",
    "alpha"}}`, or `{layer name: {"delta"}}` for a full-rank delta, plus `"bias_delta"` with a bias
    delta; `{norm name: {"weight_delta", "bias_delta"}}` for an adapted `AgentLayerNorm`. The SVD form
    adds `"lora_s"`, `"mask"`, `"importance"` and `"uncertainty"` (what --resume needs to prune on)."""
    state = {}
    for name, layer in agent_layers(module).items():
        if layer.lora_delta is not None:
            state[name] = {"delta": layer.lora_delta.detach().clone()}
        elif layer.lora_A is not None:
            state[name] = {
                "lora_A": layer.lora_A.detach().clone(),
                "lora_B": layer.lora_B.detach().clone(),
                "alpha": layer.lora_alpha,
            }
        if layer.lora_s is not None:
            state[name].update({
                "lora_s": layer.lora_s.detach().clone(),
                "mask": layer.lora_mask.clone(),
                "importance": layer.lora_importance.clone(),
                "uncertainty": layer.lora_uncertainty.clone(),
            })
        if layer.lora_bias is not None:
            state.setdefault(name, {})["bias_delta"] = layer.lora_bias.detach().clone()
    for name, norm in agent_norms(module).items():
        if norm.adapted:
            state[name] = {
                "weight_delta": norm.lora_weight.detach().clone(),
                "bias_delta": norm.lora_bias.detach().clone(),
            }
    return state


def _check_adapter_entry(name: str, layer: AgentLinear, entry: dict) -> None:
    """A saved adapter must fit its layer: shapes, and the kind and rank of adapters it already has."""
    what = f"load_lora_state_dict: layer {name!r}:"
    fits = f"(n_agents={layer.n_agents}, in={layer.in_features}, out={layer.out_features})"
    if "bias_delta" in entry:
        if layer.bias is None or tuple(entry["bias_delta"].shape) != (layer.n_agents, layer.out_features):
            raise ValueError(f"{what} saved bias delta {tuple(entry['bias_delta'].shape)} does not fit {fits}")
    if layer.adapted and ("bias_delta" in entry) != (layer.lora_bias is not None):
        has = ("the file", "the module") if "bias_delta" in entry else ("the module", "the file")
        raise ValueError(f"{what} {has[0]} has a per-agent bias delta (--lora-bias), {has[1]} none")
    if "delta" in entry:
        delta = entry["delta"]
        if tuple(delta.shape) != (layer.n_agents, layer.out_features, layer.in_features):
            raise ValueError(f"{what} saved full-rank delta {tuple(delta.shape)} does not fit {fits}")
        if layer.lora_A is not None:
            raise ValueError(f"{what} the module has a rank-{layer.lora_rank} adapter, the file a full-rank delta")
        return
    A, B = entry["lora_A"], entry["lora_B"]
    expected_A = (layer.n_agents, A.shape[1], layer.in_features)
    expected_B = (layer.n_agents, layer.out_features, A.shape[1])
    if tuple(A.shape) != expected_A or tuple(B.shape) != expected_B:
        raise ValueError(f"{what} saved lora_A {tuple(A.shape)} / lora_B {tuple(B.shape)} do not fit {fits}")
    if layer.lora_delta is not None:
        raise ValueError(f"{what} the module has a full-rank delta, the file a rank-{A.shape[1]} adapter")
    if layer.lora_A is not None and layer.lora_rank != A.shape[1]:
        raise ValueError(f"{what} rank mismatch (module {layer.lora_rank}, file {A.shape[1]})")
    if layer.lora_A is not None and ("lora_s" in entry) != (layer.lora_s is not None):
        has = ("the file", "the module") if "lora_s" in entry else ("the module", "the file")
        raise ValueError(f"{what} {has[0]} has an adapter in SVD form (--lora-target-rank), {has[1]} a rank-r product")
    if "lora_s" in entry:
        saved = {key: tuple(entry[key].shape) for key in ("lora_s", "mask", "importance", "uncertainty")}
        if any(shape != (layer.n_agents, A.shape[1]) for shape in saved.values()):
            raise ValueError(f"{what} saved SVD-form state {saved} does not fit (n_agents={layer.n_agents}, "
                             f"rank={A.shape[1]})")


def _check_norm_entry(name: str, norm: AgentLayerNorm, entry: dict) -> None:
    shape = (norm.n_agents, *norm.normalized_shape)
    saved = {key: tuple(entry[key].shape) for key in ("weight_delta", "bias_delta")}
    if any(s != shape for s in saved.values()):
        raise ValueError(f"load_lora_state_dict: norm {name!r}: saved deltas {saved} do not fit {shape}")


def load_lora_state_dict(module: nn.Module, state: dict[str, dict]) -> nn.Module:
    """Load adapters saved by `lora_state_dict`. Layers without adapters get them (frozen backbone).

    The saved layer set, agent count, kinds (rank-r, SVD form or full-rank, with or without bias and
    LayerNorm deltas) and ranks must match the module; a mismatch raises `ValueError` naming it. Returns `module`.
    """
    layers, norms = agent_layers(module), agent_norms(module)
    adapted = {n for n, layer in {**layers, **norms}.items() if layer.adapted}
    unknown = sorted(set(state) - set(layers) - set(norms))
    if unknown:
        raise ValueError(f"load_lora_state_dict: saved adapters for layers the module does not have: {unknown}")
    if adapted and adapted != set(state):
        saved_norms, own_norms = sorted(set(state) & set(norms)), sorted(adapted & set(norms))
        if saved_norms != own_norms:
            raise ValueError(f"load_lora_state_dict: LayerNorm deltas (--lora-bias) mismatch: module has them on "
                             f"{own_norms}, file on {saved_norms}")
        raise ValueError(
            f"load_lora_state_dict: layer set mismatch: module has adapters on {sorted(adapted)}, "
            f"file has {sorted(state)}"
        )
    for name, entry in state.items():
        if name in norms:
            _check_norm_entry(name, norms[name], entry)
        else:
            _check_adapter_entry(name, layers[name], entry)
    if not adapted:
        for p in module.parameters():
            p.requires_grad_(False)
    for name, entry in state.items():
        if name in norms:
            norm = norms[name]
            if not norm.adapted:
                norm.add_lora()
            with torch.no_grad():
                norm.lora_weight.copy_(entry["weight_delta"])
                norm.lora_bias.copy_(entry["bias_delta"])
            continue
        layer = layers[name]
        if "delta" in entry:
            if layer.lora_delta is None:
                layer.add_lora(1, full_rank=True)
            with torch.no_grad():
                layer.lora_delta.copy_(entry["delta"])
        else:
            if layer.lora_A is None:
                layer.add_lora(int(entry["lora_A"].shape[1]), entry["alpha"], svd="lora_s" in entry)
            with torch.no_grad():
                layer.lora_A.copy_(entry["lora_A"])
                layer.lora_B.copy_(entry["lora_B"])
                if "lora_s" in entry:
                    layer.lora_s.copy_(entry["lora_s"])
                    layer.lora_mask.copy_(entry["mask"])
                    layer.lora_importance.copy_(entry["importance"])
                    layer.lora_uncertainty.copy_(entry["uncertainty"])
            layer.lora_alpha = float(entry["alpha"])
        if "bias_delta" in entry:
            if layer.lora_bias is None:
                layer.add_bias_delta()
            with torch.no_grad():
                layer.lora_bias.copy_(entry["bias_delta"])
    return module
