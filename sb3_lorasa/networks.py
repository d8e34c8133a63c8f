"""The recurrent actor, the centralised critic and its value normaliser, used by both training scripts.

Actor (the paper's 7 adaptable layers, hidden 64, ReLU):

    [obs, one-hot id] -> LayerNorm -> fc1 -> fc2 -> fc3 -> GRU (input_proj, hidden_proj) -> fc6 -> head

Every adaptable layer is an `AgentLinear`, so one class builds every sharing scheme through its
group table: PS (1 group), NPS (one group per agent), MTL (shared trunk, per-agent head) and
SePS (one group per cluster). LoRASA's adapters go on top of any of them with `add_lora`.

For continuous actions the head is a `GaussianHead`: the mean comes from `head.mean` and the
state-independent std from `head.std_logit`, both agent-indexed, so adapters, merging and group
tables cover the std exactly as they cover every weight.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3.common.running_mean_std import RunningMeanStd
from torch import nn

from sb3_lorasa.lora import AgentGRU, AgentLayerNorm, AgentLinear, agent_layers, narrow_layers

ACTOR_LAYERS = ("fc1", "fc2", "fc3", "gru.input_proj", "gru.hidden_proj", "fc6", "head")
SHARING_MODES = ("ps", "nps", "mtl", "seps")
# Continuous actions: std = STD_SCALE * sigmoid(p) with a state-independent parameter p per action
# dim, as in the paper's code (HATRPO/HARL's parametrisation). The std stays in (0, 0.5): it can
# neither blow up nor collapse to 0 within a few updates; p starts at 1, so std starts at 0.37.
STD_SCALE, STD_LOGIT_INIT = 0.5, 1.0
# Where phase 2 trains a full-rank, zero-initialised delta instead of a rank-r product (--lora-full-rank):
# nowhere; on the std parameter only; or on every layer with r >= min(in, out), as the authors' code.
FULL_RANK_CHOICES = ("none", "std", "narrow")


def full_rank_layers(actor: nn.Module, rank: int, choice: str, layers: Sequence[str]) -> list[str]:
    """The actor layers of `layers` that get a full-rank delta under `--lora-full-rank choice`."""
    if choice not in FULL_RANK_CHOICES:
        raise ValueError(f"--lora-full-rank: choose from {', '.join(FULL_RANK_CHOICES)}, got {choice!r}")
    narrow = narrow_layers(actor, rank, layers)
    if choice == "std":
        return [name for name in narrow if name == "head.std_logit"]
    return narrow if choice == "narrow" else []


def agent_ids(n_agents: int, width: int | None = None) -> torch.Tensor:
    """The one-hot ids `(n_agents, width)` the actor and the critic append to their inputs: width
    None is `n_agents` (the identity), a larger width pads the one-hot with zeros, so a network
    fits maps with up to `width` agents, and width 0 appends no id."""
    width = n_agents if width is None else width
    if width != 0 and width < n_agents:
        raise ValueError(f"the agent id width ({width}) must be 0 or at least the number of agents ({n_agents})")
    return torch.eye(n_agents, width)


def layer_init(layer: AgentLinear, gain: float = float(np.sqrt(2))) -> AgentLinear:
    """Orthogonal weights (each group separately), zero bias: the MAPPO/CleanRL initialisation."""
    for g in range(layer.n_groups):
        nn.init.orthogonal_(layer.weight.data[g], gain)
    if layer.bias is not None:
        nn.init.zeros_(layer.bias)
    return layer


def group_tables(sharing: str, n_agents: int, clusters: Sequence[int] | None = None) -> tuple[tuple, tuple]:
    """`(n_groups, group_of_agent)` for the trunk layers and for the action head."""
    if sharing == "ps":
        trunk = (1, None)
        return trunk, trunk
    if sharing == "nps":
        own = (n_agents, None)
        return own, own
    if sharing == "mtl":
        return (1, None), (n_agents, None)
    if sharing == "seps":
        if clusters is None:
            raise ValueError("sharing 'seps' needs the agents' clusters")
        groups = (int(max(clusters)) + 1, list(clusters))
        return groups, groups
    raise ValueError(f"unknown sharing mode {sharing!r}; choose from {', '.join(SHARING_MODES)}")


class GaussianHead(nn.Module):
    """Mean `head.mean(x)` and state-independent std `STD_SCALE * sigmoid(p)` of a diagonal Gaussian.

    `p` is the weight `(n_groups, action_dim, 1)` of `head.std_logit`, an `AgentLinear` from a
    constant input of 1. So PS shares one `p`, NPS/MTL/SePS keep one per group, and with adapters
    agent i uses `p[g(i)] + (alpha / r) B_i A_i` (B_i: `action_dim x r`, A_i: `r x 1`): the paper's
    per-agent adapter on the log-std, counted like any layer's, `r * (1 + action_dim)` per agent.
    """

    def __init__(
        self, hidden_size: int, action_dim: int, n_agents: int, n_groups: int, group_of_agent: Sequence[int] | None
    ) -> None:
        super().__init__()
        self.mean = layer_init(AgentLinear(hidden_size, action_dim, n_agents, n_groups, group_of_agent), gain=0.01)
        self.std_logit = AgentLinear(1, action_dim, n_agents, n_groups, group_of_agent, bias=False)
        nn.init.constant_(self.std_logit.weight, STD_LOGIT_INIT)

    def log_std(self, agents: torch.Tensor | None = None) -> torch.Tensor:
        """`(action_dim,)` when one `p` serves every agent, else `(n_agents or len(agents), action_dim)`."""
        weight, _ = self.std_logit.effective_params(agents)
        return F.logsigmoid(weight[..., 0]) + math.log(STD_SCALE)

    def forward(
        self, x: torch.Tensor, agents: torch.Tensor | None = None, agent_major: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.mean(x, agents, agent_major)
        log_std = self.log_std(agents)
        if agent_major and log_std.dim() == 2:  # (n, A) -> (n, 1, ..., 1, A)
            log_std = log_std.reshape(len(log_std), *[1] * (mean.dim() - 2), -1)
        return mean, log_std.expand_as(mean)


class RecurrentActor(nn.Module):
    """Agent-indexed recurrent policy. Inputs are `(T, B, n_agents, obs_dim)`.

    Discrete actions: the head gives logits. Continuous actions: a `GaussianHead` gives the mean
    and the (state-independent) log-std of a diagonal Gaussian over the pre-squash action `u`;
    with `squash` the env receives `tanh(u)` rescaled to its bounds, else `u` clipped to them
    (`sb3_lorasa.vec_envs.to_env_actions`). `id_width`: see `agent_ids`.
    """

    def __init__(
        self,
        obs_dim: int,
        n_agents: int,
        action_dim: int,
        discrete: bool,
        hidden_size: int = 64,
        sharing: str = "ps",
        clusters: Sequence[int] | None = None,
        squash: bool = True,
        id_width: int | None = None,
        layer_norm: str = "input-gru",
    ) -> None:
        super().__init__()
        if layer_norm not in ("input-gru", "every-layer"):
            raise ValueError(f"layer_norm must be 'input-gru' or 'every-layer', got {layer_norm!r}")
        self.n_agents, self.action_dim, self.discrete = n_agents, action_dim, discrete
        self.squash = squash and not discrete
        self.hidden_size = hidden_size
        (n_trunk, trunk_groups), (n_head, head_groups) = group_tables(sharing, n_agents, clusters)
        self.register_buffer("agent_ids", agent_ids(n_agents, id_width))
        in_size = obs_dim + self.agent_ids.shape[1]
        self.obs_norm = AgentLayerNorm(in_size, n_agents)  # nn.LayerNorm, per-agent with --lora-bias
        self.fc1 = layer_init(AgentLinear(in_size, hidden_size, n_agents, n_trunk, trunk_groups))
        self.fc2 = layer_init(AgentLinear(hidden_size, hidden_size, n_agents, n_trunk, trunk_groups))
        self.fc3 = layer_init(AgentLinear(hidden_size, hidden_size, n_agents, n_trunk, trunk_groups))
        self.gru = AgentGRU(hidden_size, hidden_size, n_agents, n_trunk, trunk_groups)
        layer_init(self.gru.input_proj, 1.0)
        layer_init(self.gru.hidden_proj, 1.0)
        self.gru_norm = AgentLayerNorm(hidden_size, n_agents)
        # "every-layer": also a LayerNorm after each hidden layer's ReLU, as the authors' actor has them
        # (their lora_v3 mlp.py and rnn.py); the default keeps the input's and the GRU's only
        self.hidden_norms = nn.ModuleDict(
            {name: AgentLayerNorm(hidden_size, n_agents) for name in ("fc1", "fc2", "fc3", "fc6")}
        ) if layer_norm == "every-layer" else None
        self.fc6 = layer_init(AgentLinear(hidden_size, hidden_size, n_agents, n_trunk, trunk_groups))
        if discrete:
            self.head = layer_init(AgentLinear(hidden_size, action_dim, n_agents, n_head, head_groups), gain=0.01)
        else:
            self.head = GaussianHead(hidden_size, action_dim, n_agents, n_head, head_groups)

        self.compiled_forward = None

    def compile_update(self, enabled: bool = True) -> RecurrentActor:
        """`--compile`: calls under autograd (the update) run the forward through `torch.compile`;
        calls without autograd (rollouts, evaluation) stay eager, with the cached per-agent weights."""
        self.compiled_forward = torch.compile(RecurrentActor.forward) if enabled else None
        return self

    @torch.no_grad()
    def diagnostics(self) -> dict[str, float]:
        """For the logs, what shows a collapse in phase 2: each agent's mean action std (continuous
        actions) and, per adapted layer, the mean over agents of the delta's Frobenius norm (and of the
        rank kept, for adapters in SVD form)."""
        result = {}
        if not self.discrete:
            std = self.head.log_std().exp()
            std = std.expand(self.n_agents, -1) if std.dim() == 1 else std
            result.update({f"policy/std_agent{i}": float(s) for i, s in enumerate(std.mean(-1))})
        for name, layer in agent_layers(self).items():
            if layer.adapted:
                result[f"lora/delta_norm/{name}"] = float(torch.linalg.matrix_norm(layer.delta_weight()).mean())
            if layer.lora_mask is not None:  # --lora-target-rank: the mean over agents of the rank kept
                result[f"lora/kept_rank/{name}"] = float(layer.lora_mask.sum(-1).double().mean())
        return result

    def initial_state(self, batch: int, device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.zeros(batch, self.n_agents, self.hidden_size, device=device)

    def forward(
        self,
        obs: torch.Tensor,
        hidden: torch.Tensor,
        episode_starts: torch.Tensor,
        agents: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """obs `(T, B, N, D)`, hidden `(B, N, H)`, episode_starts `(T, B)`.

        Returns `(logits_or_mean, log_std_or_None, hidden_T)`, each output `(T, B, N, ...)`.
        `agents` (indices): obs and hidden hold only these agents' columns, and so do the outputs;
        agents do not interact, so each column equals its column of the full forward.
        """
        if self.compiled_forward is not None and torch.is_grad_enabled() and not torch.compiler.is_compiling():
            return self.compiled_forward(self, obs, hidden, episode_starts, agents)
        ids = self.agent_ids if agents is None else self.agent_ids[agents]
        x = torch.cat([obs, ids.expand(*obs.shape[:-1], ids.shape[-1])], dim=-1)
        # Outside autograd (rollouts, evaluation), with per-agent trunk weights (NPS, SePS, adapters,
        # merged), the actor runs agent-major, (N, T, B, features): each layer is one bmm without
        # transposes, with the same values. Training keeps (T, B, N): there the weight gradients of
        # NPS would differ in rounding. PS always keeps (T, B, N).
        major = not torch.is_grad_enabled() and any(layer.per_agent for layer in (self.fc1, self.fc2, self.fc3))
        if major:
            x, hidden = x.permute(2, 0, 1, 3), hidden.transpose(0, 1)
        x = self.fc1(self.obs_norm(x, agents, major), agents, major)
        return self.trunk(x, hidden, episode_starts, agents, major)

    def trunk(self, x: torch.Tensor, hidden: torch.Tensor, episode_starts: torch.Tensor,
              agents: torch.Tensor | None, major: bool) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """The rest of `forward` from fc1's output `x` (before its ReLU); `RecurrentCritic` computes that
        output its own way."""
        x = self.activate("fc1", x, agents, major)
        x = self.hidden_layer("fc2", x, agents, major)
        x = self.hidden_layer("fc3", x, agents, major)
        x, hidden = self.gru(x, hidden, episode_starts, agents, major)
        x = self.hidden_layer("fc6", self.gru_norm(x, agents, major), agents, major)
        out, log_std = (self.head(x, agents, major), None) if self.discrete else self.head(x, agents, major)
        if major:  # back to (T, B, N, ...)
            out, hidden = out.permute(1, 2, 0, 3).contiguous(), hidden.transpose(0, 1)
            log_std = None if log_std is None else log_std.permute(1, 2, 0, 3)
        return out, log_std, hidden


    def hidden_layer(self, name: str, x: torch.Tensor, agents: torch.Tensor | None, major: bool) -> torch.Tensor:
        """The layer `name`, then `activate`."""
        return self.activate(name, getattr(self, name)(x, agents, major), agents, major)

    def activate(self, name: str, x: torch.Tensor, agents: torch.Tensor | None, major: bool) -> torch.Tensor:
        """ReLU of the layer `name`'s output, then its LayerNorm with `layer_norm="every-layer"`."""
        x = torch.relu(x)
        return x if self.hidden_norms is None else self.hidden_norms[name](x, agents, major)


def first_layer_once_per_state(state: torch.Tensor, ids: torch.Tensor, norm: nn.LayerNorm, weight: torch.Tensor,
                               bias: torch.Tensor) -> torch.Tensor:
    """A critic's first layer for every agent, `F.linear(norm([state, ids[i]]), weight, bias)` as `(..., n, out)`
    for the id rows `ids (n, width)`, with LayerNorm and the matmul run once per state, not once per agent
    (both critics' `forward`, the identity in `Critic.forward`; tests/test_networks.py checks values and
    gradients against the definition)."""
    S = state.shape[-1]
    first = torch.cat([state, ids[0].expand(*state.shape[:-1], ids.shape[-1])], dim=-1)
    # LayerNorm that also returns its 1 / std (a function of the state only, so it needs no gradient)
    normed, _, inv_std = torch.native_layer_norm(first, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
    offsets = F.linear((ids - ids[0]) * norm.weight[S:], weight[:, S:])  # (n, out), from parameters only
    return F.linear(normed, weight, bias).unsqueeze(-2) + inv_std.unsqueeze(-1) * offsets


class Critic(nn.Module):
    """Centralised value function on `[global state, one-hot agent id]`, shared by all agents
    (`id_width`: see `agent_ids`): LayerNorm -> fc 64 -> ReLU -> fc 64 -> ReLU -> fc 1.

    The forward gives every agent exactly this network's value, at about the cost of one agent
    for the widest layer (see `forward`)."""

    def __init__(self, state_dim: int, n_agents: int, hidden_size: int = 64, id_width: int | None = None) -> None:
        super().__init__()
        self.n_agents, self.state_dim = n_agents, state_dim
        self.register_buffer("agent_ids", agent_ids(n_agents, id_width))
        in_size = state_dim + self.agent_ids.shape[1]

        def linear(i: int, o: int, gain: float) -> nn.Linear:
            layer = nn.Linear(i, o)
            nn.init.orthogonal_(layer.weight, gain)
            nn.init.zeros_(layer.bias)
            return layer

        self.net = nn.Sequential(
            nn.LayerNorm(in_size),
            linear(in_size, hidden_size, np.sqrt(2)),
            nn.ReLU(),
            linear(hidden_size, hidden_size, np.sqrt(2)),
            nn.ReLU(),
            linear(hidden_size, 1, 1.0),
        )
        self.lora: nn.Module | None = None  # per-agent adapters in phase 2 with --lora-critic (sb3_lorasa/beyond.py)

    def forward(self, state: torch.Tensor, agents: torch.Tensor | None = None) -> torch.Tensor:
        """state `(..., S)` -> normalised values `(..., n_agents)`, or `(..., len(agents))` for `agents`.

        Equal to `self.net(cat([state, id_i]))` for each agent i (tests/test_networks.py), without
        building that `(..., n_agents, S + width)` input. Every id row is one-hot (or empty without an
        id), so LayerNorm's mean and std are the same for every agent. Agent i's first layer then
        differs from the first agent's by a constant vector times LayerNorm's 1 / std:

            fc1(LN([s, id_i])) = fc1(LN([s, id_0])) + (1 / std) * W1[:, ids] (g[ids] * (id_i - id_0))

        (g: LayerNorm's weight), so LayerNorm and fc1 run once per state, not once per agent. On
        MMM2 (state 322, 10 agents) that cuts the critic's multiply-adds about 4x.
        """
        if self.lora is not None:  # --lora-critic: per-agent adapters (sb3_lorasa/beyond.py)
            return self.lora(self, state, agents)
        ids = self.agent_ids if agents is None else self.agent_ids[agents]  # (n, width)
        x = first_layer_once_per_state(state, ids, self.net[0], self.net[1].weight, self.net[1].bias)
        return self.net[5](torch.relu(self.net[3](torch.relu(x)))).squeeze(-1)

    def forward_by_definition(self, state: torch.Tensor, agents: torch.Tensor | None = None) -> torch.Tensor:
        """The critic as defined, each agent's row `[state, id_i]` through `self.net`: what `forward`
        computes with fewer operations, for the plain critic (no `--lora-critic` adapters); kept for the
        tests and benchmarks/critic_forward.py."""
        ids = self.agent_ids if agents is None else self.agent_ids[agents]
        rows = torch.cat([state.unsqueeze(-2).expand(*state.shape[:-1], len(ids), state.shape[-1]),
                          ids.expand(*state.shape[:-1], *ids.shape)], dim=-1)
        return self.net(rows).squeeze(-1)


class RecurrentCritic(nn.Module):
    """`--critic recurrent`: the authors' critic (their R_Critic: MLPBase, RNNLayer, v_out), the
    actor's own layers on `[global state, one-hot agent id]`: LayerNorm -> fc1 -> fc2 -> fc3 -> GRU ->
    fc6 -> value, LayerNorms per `layer_norm`, shared by all agents. Its last layer starts with gain 1
    (the authors' v_out), not the policy head's 0.01.

    Like the actor it carries a hidden state per env and agent, reset at episode starts, and trains on
    the same chunks from the hidden state stored at rollout time. Its input LayerNorm and fc1 run once
    per state, as the MLP critic's (`first_layer_once_per_state`): on MMM2 that cuts the critic's
    forward and backward from 620 to 375 ms per update epoch (10 agents, 3200 states, on 2026-12-24)."""

    def __init__(self, state_dim: int, n_agents: int, hidden_size: int = 64, id_width: int | None = None,
                 layer_norm: str = "input-gru") -> None:
        super().__init__()
        self.n_agents, self.state_dim, self.hidden_size = n_agents, state_dim, hidden_size
        self.body = RecurrentActor(state_dim, n_agents, 1, discrete=True, hidden_size=hidden_size, id_width=id_width,
                                   layer_norm=layer_norm)
        layer_init(self.body.head, gain=1.0)

    def initial_state(self, batch: int, device: torch.device | str = "cpu") -> torch.Tensor:
        return self.body.initial_state(batch, device)

    def forward(self, state: torch.Tensor, hidden: torch.Tensor, episode_starts: torch.Tensor,
                agents: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """state `(T, B, S)`, hidden `(B, N, H)`, episode_starts `(T, B)` -> (normalised values `(T, B, N)`,
        hidden after the last step `(B, N, H)`); with `agents`, hidden and outputs hold their columns."""
        body = self.body  # one shared network: no groups, no adapters (--lora-critic needs the MLP critic)
        ids = body.agent_ids if agents is None else body.agent_ids[agents]
        x = first_layer_once_per_state(state, ids, body.obs_norm, body.fc1.weight[0], body.fc1.bias[0])
        values, _, hidden = body.trunk(x, hidden, episode_starts, agents, major=False)
        return values.squeeze(-1), hidden

    def forward_by_definition(self, state: torch.Tensor, hidden: torch.Tensor, episode_starts: torch.Tensor,
                              agents: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The critic as defined, each agent's row `[state, id_i]` through the body: what `forward`
        computes with fewer operations (as `Critic.forward`), kept for the tests."""
        n = self.n_agents if agents is None else len(agents)
        rows = state.unsqueeze(-2).expand(*state.shape[:-1], n, state.shape[-1])
        values, _, hidden = self.body(rows, hidden, episode_starts, agents)
        return values.squeeze(-1), hidden


class ValueNormalizer:
    """MAPPO's ValueNorm, on SB3's RunningMeanStd: the critic predicts normalised values; returns are
    normalised for its loss."""

    def __init__(self) -> None:
        self.stats = RunningMeanStd(shape=())

    def update(self, returns: np.ndarray) -> None:
        self.stats.update(returns.reshape(-1))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - float(self.stats.mean)) / float(np.sqrt(self.stats.var + 1e-8))

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * float(np.sqrt(self.stats.var + 1e-8)) + float(self.stats.mean)

    def state_dict(self) -> dict:
        return {"mean": float(self.stats.mean), "var": float(self.stats.var), "count": float(self.stats.count)}

    def load_state_dict(self, state: dict) -> None:
        self.stats.mean, self.stats.var, self.stats.count = (
            np.float64(state["mean"]),
            np.float64(state["var"]),
            float(state["count"]),
        )
