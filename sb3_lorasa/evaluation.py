"""Deterministic evaluation with the adapters merged into per-agent weights (paper Algorithm 3), one
policy step of a single env, and GIF capture of the rendered frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

import envs
from sb3_lorasa.distributions import action_distribution
from sb3_lorasa.lora import merge_lora
from sb3_lorasa.networks import RecurrentActor
from sb3_lorasa.vec_envs import EnvSpec, to_env_actions


@torch.no_grad()
def policy_step(
    policy: RecurrentActor, obs: dict, hidden: torch.Tensor, start: torch.Tensor, spec: EnvSpec, deterministic: bool
) -> tuple[np.ndarray, torch.Tensor]:
    """One step of a single (non-vectorised) `ArrayEnv`: `(env action, next hidden state)`."""
    x = torch.as_tensor(obs["obs"], device=hidden.device)[None, None]
    out, log_std, hidden = policy(x, hidden, start)
    masks = torch.as_tensor(obs["action_mask"], device=hidden.device) if spec.discrete else None
    action = action_distribution(out, log_std, masks).get_actions(deterministic=deterministic)
    action = action.reshape(spec.n_agents) if spec.discrete else action.reshape(spec.n_agents, -1)
    return to_env_actions(action, spec, policy.squash), hidden


@torch.no_grad()
def evaluate(
    actor: RecurrentActor,
    env: envs.ArrayEnv,
    spec: EnvSpec,
    episodes: int,
    seed: int,
    device: torch.device | str = "cpu",
    frames: list | None = None,
) -> dict[str, float]:
    """Deterministic episodes (argmax / mean action) with the merged actor.

    Returns the mean episodic return and, for envs that report `battle_won`, the win rate. Appends
    `env.render()` frames to `frames` when given.
    """
    policy = merge_lora(actor).eval()
    returns, wins = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        hidden = policy.initial_state(1, device)
        start = torch.ones(1, 1, device=device)
        done, info = False, {}
        while not done:
            if frames is not None:
                frames.append(env.render())
            action, hidden = policy_step(policy, obs, hidden, start, spec, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            start = torch.zeros(1, 1, device=device)
        returns.append(info["episode"]["r"])
        if "battle_won" in info:
            wins.append(float(info["battle_won"]))
    result = {"episodic_return": float(np.mean(returns))}
    if wins:
        result["win_rate"] = float(np.mean(wins))
    return result


def write_gif(frames: list[np.ndarray], path: str | Path, fps: int = 15) -> Path:
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    return path
