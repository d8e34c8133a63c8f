"""Rollout storage for recurrent multi-agent PPO, on top of SB3's `RolloutBuffer`.

Agents are folded into SB3's env axis (`n_envs = num_envs * n_agents`), so SB3 stores
observations, actions, rewards, values, log-probs and computes GAE for us. This subclass adds what
MAPPO needs beside them (the global state, action masks, alive flags, the hidden states of the actor
and of a recurrent critic, the critic's normalised predictions), the way sb3-contrib's
`MaskableRolloutBuffer` adds masks.

SB3's `RolloutBuffer.get()` shuffles single time steps, which a recurrent policy cannot train on,
so `recurrent_chunks` replaces it: it cuts the rollout into chunks of `chunk_len` steps, each
starting from the hidden state stored at rollout time, and keeps the agent axis intact.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import NamedTuple

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer


class RecurrentBatch(NamedTuple):
    """One minibatch of chunks; shapes `(L, B, N, ...)` with L = chunk length, B = chunks."""

    obs: torch.Tensor
    actions: torch.Tensor
    old_log_probs: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    old_values_norm: torch.Tensor
    states: torch.Tensor  # (L, B, S)
    alive: torch.Tensor
    action_masks: torch.Tensor | None
    episode_starts: torch.Tensor  # (L, B)
    hidden: torch.Tensor  # (B, N, H): the actor's state before the chunk's first step
    index: torch.Tensor  # (B,): chunk ids, to look up per-chunk data the caller keeps (A2PO)
    agents: torch.Tensor | None = None  # the agents whose columns the batch holds (None: all N)
    old_log_probs_dims: torch.Tensor | None = None  # (L, B, N, A): continuous actions, per action dim
    critic_hidden: torch.Tensor | None = None  # (B, N, H): a recurrent critic's state before the chunk


class MultiAgentRolloutBuffer(RolloutBuffer):
    """`(num_steps, num_envs * n_agents)` SB3 buffer plus multi-agent extras of shape `(T, E, N, ...)`."""

    def __init__(
        self,
        num_steps: int,
        num_envs: int,
        n_agents: int,
        obs_dim: int,
        state_dim: int,
        agent_action_space: spaces.Space,
        hidden_size: int,
        gamma: float,
        gae_lambda: float,
    ) -> None:
        self.num_envs, self.n_agents = num_envs, n_agents
        self.state_dim, self.hidden_size = state_dim, hidden_size
        self.n_actions = int(agent_action_space.n) if isinstance(agent_action_space, spaces.Discrete) else 0
        self.action_dims = 0 if self.n_actions else int(np.prod(agent_action_space.shape))
        obs_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        super().__init__(num_steps, obs_space, agent_action_space, "cpu", gae_lambda, gamma, num_envs * n_agents)

    def reset(self) -> None:
        super().reset()
        T, E, N = self.buffer_size, self.num_envs, self.n_agents
        self.states = np.zeros((T, E, self.state_dim), np.float32)
        self.alive = np.zeros((T, E, N), np.float32)
        self.action_masks = np.ones((T, E, N, self.n_actions), np.float32) if self.n_actions else None
        self.hidden = np.zeros((T, E, N, self.hidden_size), np.float32)
        self.values_norm = np.zeros((T, E, N), np.float32)
        self.critic_hidden: np.ndarray | None = None  # (T, E, N, H) once a recurrent critic's state is stored
        # continuous actions: the rollout's log-prob of each action dim (for a per-dimension PPO ratio)
        self.log_probs_dims = np.zeros((T, E, N, self.action_dims), np.float32) if self.action_dims else None
        self._chunks: tuple | None = None  # ((chunk_len, device), chunked fields) until the buffer changes
        self._no_values = torch.zeros(E * N)

    def compute_returns_and_advantage(self, last_values: torch.Tensor, dones: np.ndarray) -> None:
        super().compute_returns_and_advantage(last_values, dones)
        self._chunks = None

    def add_step(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        episode_starts: np.ndarray,
        log_probs: torch.Tensor,
        states: np.ndarray,
        alive: np.ndarray,
        action_masks: np.ndarray | None,
        hidden: torch.Tensor,
        log_probs_dims: torch.Tensor | None = None,
        critic_hidden: torch.Tensor | None = None,
    ) -> None:
        """Store one vector step. Per-agent arrays (rewards included) are `(E, N, ...)`; `episode_starts` `(E,)`.
        `log_probs_dims` `(E, N, A)`: the log-prob of each action dim (continuous actions; else not kept).
        `critic_hidden` `(E, N, H)`: a recurrent critic's state before this step.
        The critic's values come after the rollout, all steps at once: `set_values`."""
        pos, E, N = self.pos, self.num_envs, self.n_agents
        self._chunks = None
        self.states[pos] = states
        self.alive[pos] = alive
        if self.action_masks is not None:
            self.action_masks[pos] = action_masks
        self.hidden[pos] = hidden.cpu().numpy()
        if log_probs_dims is not None:
            self.log_probs_dims[pos] = log_probs_dims.cpu().numpy()
        if critic_hidden is not None:
            if self.critic_hidden is None:
                self.critic_hidden = np.zeros((self.buffer_size, *critic_hidden.shape), np.float32)
            self.critic_hidden[pos] = critic_hidden.cpu().numpy()
        self.add(
            obs.reshape(E * N, -1),
            actions.reshape(E * N, -1),
            rewards.reshape(E * N),
            np.repeat(episode_starts, N),
            self._no_values,  # filled by set_values
            log_probs.reshape(-1),
        )

    def set_values(self, values_norm: torch.Tensor, values: torch.Tensor) -> None:
        """The critic's normalised and denormalised values of every stored step, `(T, E, N)` each:
        one batched pass of the MLP critic over `self.states` after the rollout, not one per step (a
        recurrent critic's come from the rollout's steps)."""
        self._chunks = None
        self.values_norm[:] = values_norm.cpu().numpy()
        self.values[:] = values.cpu().numpy().reshape(self.values.shape)

    def per_agent(self, array: np.ndarray) -> np.ndarray:
        """View an SB3 field `(T, E*N, ...)` as `(T, E, N, ...)`."""
        return array.reshape(self.buffer_size, self.num_envs, self.n_agents, *array.shape[2:])

    def chunked(self, array: np.ndarray, chunk_len: int, device: torch.device | str = "cpu") -> torch.Tensor:
        """`(T, E, ...)` -> `(L, T/L * E, ...)`: chunk c = (start block c // E, env c % E)."""
        T, E = self.buffer_size, self.num_envs
        if T % chunk_len:
            raise ValueError(f"num_steps ({T}) must be a multiple of the chunk length ({chunk_len})")
        array = array.reshape(T // chunk_len, chunk_len, E, *array.shape[2:])
        array = np.swapaxes(array, 0, 1).reshape(chunk_len, T // chunk_len * E, *array.shape[3:])
        return torch.as_tensor(array, device=device)

    def chunked_fields(self, chunk_len: int, device: torch.device | str = "cpu") -> dict[str, torch.Tensor | None]:
        """Every stored field of `RecurrentBatch` but the advantages, in chunks of all agents.

        Made once and kept until the buffer changes (`add_step`, `compute_returns_and_advantage`,
        `reset`), so the epochs of an update and A2PO's turns do not cut the rollout again.
        """
        key = (chunk_len, str(device))
        if self._chunks is None or self._chunks[0] != key:
            fields = dict(
                obs=self.per_agent(self.observations),
                actions=self.per_agent(self.actions),
                old_log_probs=self.per_agent(self.log_probs),
                old_log_probs_dims=self.log_probs_dims,
                returns=self.per_agent(self.returns),
                old_values_norm=self.values_norm,
                states=self.states,
                alive=self.alive,
                action_masks=self.action_masks,
                episode_starts=self.per_agent(self.episode_starts)[:, :, 0],
            )
            chunks = {k: None if v is None else self.chunked(v, chunk_len, device) for k, v in fields.items()}
            chunks["hidden"] = self.chunked(self.hidden, chunk_len, device)[0]  # the state at each chunk's first step
            chunks["critic_hidden"] = (None if self.critic_hidden is None
                                       else self.chunked(self.critic_hidden, chunk_len, device)[0])
            self._chunks = (key, chunks)
        return self._chunks[1]

    def agent_fields(self, chunks: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """`(obs, actions, action_masks)` of `chunked_fields`, discrete actions without their last axis of 1."""
        actions = chunks["actions"].squeeze(-1) if self.n_actions else chunks["actions"]
        return chunks["obs"], actions, chunks["action_masks"]

    def recurrent_chunks(
        self,
        chunk_len: int,
        num_minibatches: int,
        generator: torch.Generator | None = None,
        advantages: np.ndarray | None = None,
        device: torch.device | str = "cpu",
        agents: Sequence[int] | None = None,
    ) -> Iterator[RecurrentBatch]:
        """Yield `num_minibatches` minibatches of shuffled chunks covering the whole rollout.

        `advantages` `(T, E, N)` overrides the buffer's own (A2PO recomputes them per agent).
        `agents` keeps only these agents' columns (A2PO's turn of one agent); pass `mb.agents` on
        to the actor and the critic. The chunks and their order do not depend on `agents`.
        """
        fields = dict(self.chunked_fields(chunk_len, device))
        adv = self.per_agent(self.advantages) if advantages is None else advantages
        fields["advantages"] = self.chunked(adv.astype(np.float32), chunk_len, device)
        agent_index = None
        if agents is not None:
            agent_index = torch.as_tensor(np.asarray(agents, dtype=np.int64), device=device)
            shared = ("states", "episode_starts")  # (L, C, ...) without an agent axis; hidden is (C, N, H)
            fields = {
                k: v if v is None or k in shared else v.index_select(1 if k.endswith("hidden") else 2, agent_index)
                for k, v in fields.items()
            }
        n_chunks = fields["obs"].shape[1]
        order = torch.randperm(n_chunks, generator=generator)
        for idx in order.chunk(num_minibatches):  # hidden states are (C, N, H), every other field (L, C, ...)
            yield RecurrentBatch(
                **{k: None if v is None else v[idx] if k.endswith("hidden") else v[:, idx] for k, v in fields.items()},
                index=idx,
                agents=agent_index,
            )
