"""Action distributions over the agent axis `(..., N, A)`: SB3's / sb3-contrib's distribution objects
(`action_distribution`) and the same arithmetic without them for the hot paths (`sample_actions`,
`action_log_probs`).
"""

from __future__ import annotations

import math

import torch
from sb3_contrib.common.maskable.distributions import MaskableCategoricalDistribution
from stable_baselines3.common.distributions import DiagGaussianDistribution, Distribution


def action_distribution(
    out: torch.Tensor, log_std: torch.Tensor | None, action_masks: torch.Tensor | None
) -> Distribution:
    """SB3 distribution over the flattened leading axes (SB3's distributions expect `(batch, A)`).

    Discrete: sb3-contrib's masked categorical (unavailable actions get no probability in
    sampling, log-prob and entropy). Continuous: SB3's diagonal Gaussian. Reshape log-probs and
    entropies back with `.reshape(out.shape[:-1])`.
    """
    flat = out.reshape(-1, out.shape[-1])
    if log_std is None:
        dist = MaskableCategoricalDistribution(out.shape[-1]).proba_distribution(flat)
        if action_masks is not None:
            dist.apply_masking(action_masks.reshape(flat.shape) > 0)
        return dist
    return DiagGaussianDistribution(out.shape[-1]).proba_distribution(flat, log_std.reshape(flat.shape))


def sample_actions(
    out: torch.Tensor, log_std: torch.Tensor | None, action_masks: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """`(actions, log_probs)` sampled from `action_distribution(out, log_std, action_masks)`, for the rollout.

    The same arithmetic and the same random draws as the SB3 / sb3-contrib objects (so the same
    actions for the same seed, tests/test_fast_paths.py), without building distribution objects
    at every step. Shapes: out `(..., A)`; actions `(...)` discrete, `(..., A)` continuous; log_probs `(...)`.
    """
    if log_std is None:
        logits = _masked_log_softmax(out, action_masks)
        flat = logits.reshape(-1, logits.shape[-1])
        actions = torch.multinomial(flat.softmax(-1), 1, True).T.reshape(out.shape[:-1])
        return actions, logits.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    std = torch.ones_like(out) * log_std.exp()  # torch's Normal.rsample, as SB3
    actions = out + torch.empty(out.shape, dtype=out.dtype, device=out.device).normal_() * std
    return actions, _gaussian_log_prob(actions, out, std)


def action_log_probs(
    out: torch.Tensor,
    log_std: torch.Tensor | None,
    action_masks: torch.Tensor | None,
    actions: torch.Tensor,
    per_dim: bool = False,
) -> torch.Tensor:
    """`action_distribution(out, log_std, action_masks).log_prob(actions)` (the same arithmetic, so the
    same values: tests/test_fast_paths.py) without distribution objects, in the shape `out.shape[:-1]`.
    `per_dim` (continuous actions): one log-prob per action dim, shape `out.shape`, that sum to it."""
    if log_std is None:
        return _masked_log_softmax(out, action_masks).gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    return _gaussian_log_prob(actions, out, torch.ones_like(out) * log_std.exp(), per_dim)


def _masked_log_softmax(out: torch.Tensor, action_masks: torch.Tensor | None) -> torch.Tensor:
    """sb3-contrib's masked logits: normalised, masked with -1e8 (or not) and normalised again."""
    logits = out - out.logsumexp(dim=-1, keepdim=True)
    if action_masks is not None:
        logits = torch.where(action_masks > 0, logits, torch.tensor(-1e8, dtype=logits.dtype, device=logits.device))
    return logits - logits.logsumexp(dim=-1, keepdim=True)


def _gaussian_log_prob(
    actions: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, per_dim: bool = False
) -> torch.Tensor:
    """torch's Normal.log_prob, summed over the action dims as SB3 does (unless `per_dim`)."""
    log_probs = -((actions - mean) ** 2) / (2 * std**2) - std.log() - math.log(math.sqrt(2 * math.pi))
    return log_probs if per_dim else log_probs.sum(-1)


def flat_actions(actions: torch.Tensor, discrete: bool) -> torch.Tensor:
    """Actions `(..., N, A)` / `(..., N)` -> the `(batch, ...)` layout SB3's `log_prob` takes."""
    return actions.reshape(-1) if discrete else actions.reshape(-1, actions.shape[-1])
