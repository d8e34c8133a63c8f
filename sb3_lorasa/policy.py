"""A trained actor as a policy object, for use outside the training scripts.

    policy = load_policy("runs/<run>")                  # run dir or checkpoint folder, safely loaded
    env = policy.make_env(render_mode="rgb_array")      # the env it was trained on, as in training
    obs, _ = env.reset(seed=0)
    actions, state = policy.predict(obs)                # (N,) or (N, A) env actions, GRU state (N, H)
    obs, reward, terminated, truncated, info = env.step(actions)
    actions, state = policy.predict(obs, state, episode_start=terminated or truncated)

`predict` follows sb3-contrib's `RecurrentPPO.predict`: the caller carries the recurrent state and
says where episodes start. The adapters are merged into plain per-agent weights once, at load
(paper Algorithm 3), so inference costs what a network without adapters costs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_lorasa.checkpoints import check_compatible, load_actor
from sb3_lorasa.distributions import action_distribution
from sb3_lorasa.lora import merge_lora
from sb3_lorasa.vec_envs import EnvSpec, env_options, make_array_env, to_env_actions

__all__ = ["LoRASAPolicy", "load_policy"]


class LoRASAPolicy:
    """The merged actor of a checkpoint with the spec of the env it was trained on.

    Attributes: `env_id` (the `--env` of the run), `env_options` (its env options: a combat map's
    padded layout, `--max-allies` / `--max-enemies`), `n_agents`, `observation_space` and
    `action_space` (those of `envs.ArrayEnv`, the env the scripts train on), `spec` (`EnvSpec`),
    `actor` (merged, in eval mode), `global_step` of the checkpoint and `device`.
    """

    def __init__(
        self,
        actor: torch.nn.Module,
        env_id: str,
        global_step: int,
        device: torch.device | str,
        env_options: dict[str, Any] | None = None,
    ) -> None:
        self.env_id = env_id
        self.env_options = dict(env_options or {})
        self.global_step = global_step
        self.device = torch.device(device)
        env = make_array_env(env_id, **self.env_options)
        self.spec = EnvSpec.of(env)
        self.observation_space, self.action_space = env.observation_space, env.action_space
        env.close()
        self.n_agents = self.spec.n_agents
        self.actor = merge_lora(actor).to(self.device).eval()
        self.actor.requires_grad_(False)

    def make_env(self, render_mode: str | None = None) -> Any:
        """A fresh `envs.ArrayEnv` over the PettingZoo env of `env_id`, made as the scripts make it."""
        return make_array_env(self.env_id, render_mode=render_mode, **self.env_options)

    def initial_state(self, n_envs: int | None = None) -> np.ndarray:
        """Zero GRU state: `(N, H)`, or `(n_envs, N, H)`."""
        state = np.zeros((n_envs or 1, self.n_agents, self.actor.hidden_size), np.float32)
        return state[0] if n_envs is None else state

    @torch.no_grad()
    def predict(
        self,
        obs: np.ndarray | dict,
        state: np.ndarray | None = None,
        episode_start: np.ndarray | bool | None = None,
        deterministic: bool = True,
        action_masks: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """`(actions, next state)` for one step of one env or of `E` envs.

        obs: `(N, D)` or `(E, N, D)`, or the dict that `ArrayEnv` (or an SB3 vec env of them)
            returns; its `action_mask` is used unless `action_masks` is given.
        state: the GRU state this method returned last, `(N, H)` / `(E, N, H)`; None: zeros.
        episode_start: `()` / `(E,)`, true where an episode begins (the state is reset there).
        deterministic: argmax / Gaussian mean (what `--eval-only` uses), else a sample.
        action_masks: discrete actions, `(N, A)` / `(E, N, A)`, nonzero = legal.

        Returns env actions, `(N,)` / `(E, N)` ints or `(N, A)` / `(E, N, A)` floats within the
        env's bounds, and the next state, float32 of the shape of `state`.
        """
        if isinstance(obs, dict):
            if action_masks is None and self.spec.discrete:
                action_masks = obs.get("action_mask")
            obs = obs["obs"]
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.device)
        single = x.dim() == 2
        if single:
            x = x[None]
        if x.dim() != 3 or x.shape[1:] != (self.n_agents, self.spec.obs_dim):
            n, d = self.n_agents, self.spec.obs_dim
            raise ValueError(f"predict: obs must have shape ({n}, {d}) or (E, {n}, {d}), got {tuple(np.shape(obs))}")
        n_envs = x.shape[0]
        if state is None:
            hidden = self.actor.initial_state(n_envs, self.device)
        else:
            hidden = torch.as_tensor(np.asarray(state), dtype=torch.float32, device=self.device)
            hidden = hidden.reshape(n_envs, self.n_agents, self.actor.hidden_size)
        if episode_start is None:
            episode_start = np.zeros(n_envs)
        start = torch.as_tensor(np.asarray(episode_start, dtype=np.float32), device=self.device).reshape(1, n_envs)
        out, log_std, hidden = self.actor(x[None], hidden, start)
        masks = None
        if self.spec.discrete and action_masks is not None:
            masks = torch.as_tensor(np.asarray(action_masks), device=self.device).reshape(out.shape)
        actions = action_distribution(out, log_std, masks).get_actions(deterministic=deterministic)
        actions = actions.reshape(out.shape[1:-1] if self.spec.discrete else out.shape[1:])
        env_actions = to_env_actions(actions, self.spec, self.actor.squash)
        next_state = hidden.cpu().numpy()
        if single:
            return env_actions[0], next_state[0]
        return env_actions, next_state


def load_policy(checkpoint: str | Path, device: torch.device | str = "cpu") -> LoRASAPolicy:
    """The policy of a run dir or checkpoint folder of either training script.

    Reads only `backbone.pt` and `adapters.pt`, with `torch.load(weights_only=True)`, so a
    checkpoint from anyone is safe to load; a file that needs pickle, or a checkpoint that does
    not fit its env, raises `ConfigError`.
    """
    actor, backbone = load_actor(checkpoint)
    args = backbone["args"]
    options = env_options(args["env"], args.get("max_allies"), args.get("max_enemies"))
    policy = LoRASAPolicy(actor, args["env"], int(backbone["global_step"]), device, options)
    check_compatible(backbone["arch"], policy.spec.meta(), f"checkpoint {str(checkpoint)!r}")
    return policy
