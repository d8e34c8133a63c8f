"""The recurrent actor and the centralised critic used by both training scripts.

Actor (the paper's 7 adaptable layers, hidden 64, ReLU):

    [obs, one-hot id] -> LayerNorm -> fc1 -> fc2 -> fc3 -> GRU (input_proj, hidden_proj) -> fc6 -> head

Every adaptable layer is an `AgentLinear`, so one class builds every sharing scheme through its
group table: PS (1 group), NPS (one group per agent), MTL (shared trunk, per-agent head) and
SePS (one group per cluster). LoRASA's adapters go on top of any of them with `add_lora`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from sb3_lorasa.lora import AgentGRU, AgentLinear

ACTOR_LAYERS = ("fc1", "fc2", "fc3", "gru.input_proj", "gru.hidden_proj", "fc6", "head")
SHARING_MODES = ("ps", "nps", "mtl", "seps")
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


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


class RecurrentActor(nn.Module):
    """Agent-indexed recurrent policy. Inputs are `(T, B, n_agents, obs_dim)`.

    Discrete actions: the head gives logits. Continuous actions: the head gives the mean and
    log-std of a diagonal Gaussian, so per-agent adapters on the head adapt both (as in the paper).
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
    ) -> None:
        super().__init__()
        self.n_agents, self.action_dim, self.discrete = n_agents, action_dim, discrete
        self.hidden_size = hidden_size
        (n_trunk, trunk_groups), (n_head, head_groups) = group_tables(sharing, n_agents, clusters)
        in_size = obs_dim + n_agents
        self.register_buffer("agent_ids", torch.eye(n_agents))
        self.obs_norm = nn.LayerNorm(in_size)
        self.fc1 = layer_init(AgentLinear(in_size, hidden_size, n_agents, n_trunk, trunk_groups))
        self.fc2 = layer_init(AgentLinear(hidden_size, hidden_size, n_agents, n_trunk, trunk_groups))
        self.fc3 = layer_init(AgentLinear(hidden_size, hidden_size, n_agents, n_trunk, trunk_groups))
        self.gru = AgentGRU(hidden_size, hidden_size, n_agents, n_trunk, trunk_groups)
        layer_init(self.gru.input_proj, 1.0)
        layer_init(self.gru.hidden_proj, 1.0)
        self.gru_norm = nn.LayerNorm(hidden_size)
        self.fc6 = layer_init(AgentLinear(hidden_size, hidden_size, n_agents, n_trunk, trunk_groups))
        head_out = action_dim if discrete else 2 * action_dim
        self.head = layer_init(AgentLinear(hidden_size, head_out, n_agents, n_head, head_groups), gain=0.01)

    def initial_state(self, batch: int, device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.zeros(batch, self.n_agents, self.hidden_size, device=device)

    def forward(
        self, obs: torch.Tensor, hidden: torch.Tensor, episode_starts: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """obs `(T, B, N, D)`, hidden `(B, N, H)`, episode_starts `(T, B)`.

        Returns `(logits_or_mean, log_std_or_None, hidden_T)`, each output `(T, B, N, ...)`.
        """
        ids = self.agent_ids.expand(*obs.shape[:-1], self.n_agents)
        x = self.obs_norm(torch.cat([obs, ids], dim=-1))
        x = torch.relu(self.fc1(x))
        x = torch.relu(self.fc2(x))
        x = torch.relu(self.fc3(x))
        x, hidden = self.gru(x, hidden, episode_starts)
        x = torch.relu(self.fc6(self.gru_norm(x)))
        out = self.head(x)
        if self.discrete:
            return out, None, hidden
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX), hidden


class Critic(nn.Module):
    """Centralised value function on `[global state, one-hot agent id]`, shared by all agents."""

    def __init__(self, state_dim: int, n_agents: int, hidden_size: int = 64) -> None:
        super().__init__()
        self.n_agents = n_agents
        self.register_buffer("agent_ids", torch.eye(n_agents))
        in_size = state_dim + n_agents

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

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """state `(..., S)` -> normalised values `(..., n_agents)`."""
        state = state.unsqueeze(-2).expand(*state.shape[:-1], self.n_agents, state.shape[-1])
        ids = self.agent_ids.expand(*state.shape[:-1], self.n_agents)
        return self.net(torch.cat([state, ids], dim=-1)).squeeze(-1)
