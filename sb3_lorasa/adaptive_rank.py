"""Beyond the paper: `--lora-target-rank R`, a rank per agent and layer chosen by the data (AdaLoRA).

The paper gives every adapter the same rank r and names "dynamic rank adaptation per layer and agent
type" as future work, citing AdaLoRA (Zhang et al., ICLR 2023). This is AdaLoRA's idea on LoRASA's
per-agent adapters, written from the paper (no code of any project):

    delta_i = (alpha / r) P_i diag(s_i * m_i) Q_i     P_i: out x r, s_i: r, Q_i: r x in, m_i in {0, 1}^r

per adapted layer and agent (`AgentLinear.add_lora(svd=True)` in sb3_lorasa/lora.py, which stores
P_i as `lora_B`, Q_i as `lora_A`, s_i as `lora_s` and m_i as `lora_mask`). Every layer starts at
rank r = `--rank` with s = 0 (the policy is unchanged at the switch) and orthonormal P, Q; then

1. **Orthogonality.** `orthogonality_penalty`, `||P_i^T P_i - I||_F^2 + ||Q_i Q_i^T - I||_F^2` averaged
   over layers and agents, joins the actor loss times `--lora-orth-coef`, so that P and Q stay close
   to orthonormal and the s are the delta's singular values (times alpha / r): removing s_k then
   removes one direction of the delta and leaves the others as they are.
2. **Importance.** After each gradient step, `update_importance` scores each singular value by
   AdaLoRA's smoothed sensitivity times its uncertainty: with `I = |s_k dL/ds_k|`, the first-order
   change of the loss when s_k is set to zero, which is exactly what pruning does,

       I_bar <- b1 I_bar + (1 - b1) I,     U_bar <- b2 U_bar + (1 - b2) |I - I_bar|,     score = I_bar U_bar

   (b1 = b2 = 0.85, AdaLoRA's). Our simplification: AdaLoRA adds to the score of triplet k the mean
   sensitivities of the entries of P's column k and Q's row k; we score s_k alone, since masking
   triplet k sets s_k to zero and no entry of P or Q, and the state is then two `(n_agents, r)`
   tensors per layer (`lora_importance`, `lora_uncertainty`) instead of two copies of every P and Q.
3. **Pruning to a budget.** The total budget is `R x (SVD-form layers x agents)` kept singular values,
   shared by all agents and layers (AdaLoRA's `target_r`: an average rank, so one flag fits any env);
   it starts at `r x (layers x agents)` and follows AdaLoRA's cubic schedule over phase 2
   (`rank_budget`): the initial total until WARMUP (10%) of phase 2, then

       b(t) = B + floor((b0 - B) (1 - (t - WARMUP) / (1 - FINAL - WARMUP))^3),

   reaching B exactly at 1 - FINAL (70%) and holding it for the last 30%. After each phase-2
   iteration `prune_to_budget` masks the kept singular values with the lowest scores, over all agents
   and layers at once, down to b(t). A masked value is set to zero, as are its Adam moments, and its
   gradient is zero (the forward uses s * m), so it never changes again: pruning is permanent (with
   the score of s alone, a zeroed s would score zero for ever anyway).

How it combines with the other phase-2 options: narrow layers (r >= min(in, out), the std parameter
and a MaMuJoCo mean head) keep what `--lora-full-rank` gives them, a full-rank delta or a rank-r
product, outside the budget and never pruned (P^T P = I cannot hold there, and the delta has no more
than min(in, out) directions anyway). `--lora-bias` deltas train as usual and are not pruned.
`--alternate` works: in the backbone's blocks the adapters have no gradient, so their importance
waits, while the budget schedule goes on. `--lora-critic` gives the critic its usual fixed-rank
adapters: the SVD form is on the actor only. With A2PO each agent's turn updates only that agent's
importance and penalty (`agents=`). `--lora-init` applies only to the layers outside the SVD form.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from sb3_lorasa.lora import AgentLinear, agent_layers

BETA1 = BETA2 = 0.85  # AdaLoRA's smoothing of the sensitivity and of its uncertainty
WARMUP, FINAL = 0.1, 0.3  # fractions of phase 2: no pruning before WARMUP, the final budget from 1 - FINAL on


def svd_layers(actor: nn.Module) -> dict[str, AgentLinear]:
    """The layers whose adapters are in SVD form, by name, in forward order."""
    return {name: layer for name, layer in agent_layers(actor).items() if layer.lora_s is not None}


def orthogonality_penalty(actor: nn.Module, agents: torch.Tensor | None = None) -> torch.Tensor:
    """`||P_i^T P_i - I||_F^2 + ||Q_i Q_i^T - I||_F^2`, the mean over the SVD-form layers and the agents
    (or `agents`, A2PO's turn); zero for orthonormal P and Q. A 0-d tensor (0 without such layers)."""
    terms = []
    for layer in svd_layers(actor).values():
        P, Q = (layer.lora_B, layer.lora_A) if agents is None else (layer.lora_B[agents], layer.lora_A[agents])
        eye = torch.eye(layer.lora_rank, device=P.device, dtype=P.dtype)
        p_term = (P.transpose(1, 2) @ P - eye).pow(2).sum((1, 2))  # (n,): one per agent
        q_term = (Q @ Q.transpose(1, 2) - eye).pow(2).sum((1, 2))
        terms.append(p_term + q_term)
    return torch.cat(terms).mean() if terms else torch.zeros(())


@torch.no_grad()
def update_importance(actor: nn.Module, agents: torch.Tensor | None = None) -> None:
    """After a gradient step: fold each singular value's sensitivity `|s_k dL/ds_k|` (its gradient is
    still in `.grad`) into the smoothed importance and uncertainty of the agents trained (`agents`,
    default all). Layers whose singular values have no gradient (`--alternate`'s backbone blocks) wait."""
    for layer in svd_layers(actor).values():
        if layer.lora_s.grad is None:
            continue
        rows = slice(None) if agents is None else agents
        sensitivity = (layer.lora_s * layer.lora_s.grad).abs()[rows]
        importance = BETA1 * layer.lora_importance[rows] + (1 - BETA1) * sensitivity
        uncertainty = BETA2 * layer.lora_uncertainty[rows] + (1 - BETA2) * (sensitivity - importance).abs()
        layer.lora_importance[rows], layer.lora_uncertainty[rows] = importance, uncertainty


def rank_budget(progress: float, initial: int, final: int) -> int:
    """The total number of kept singular values at `progress` (0 at the switch, 1 at the end of phase 2):
    `initial` until WARMUP, `final` from 1 - FINAL on, AdaLoRA's cubic decrease in between (never above
    `initial`, never below `final`, non-increasing in `progress`)."""
    if progress <= WARMUP:
        return initial
    if progress >= 1 - FINAL:
        return final
    left = 1 - (progress - WARMUP) / (1 - FINAL - WARMUP)
    return final + math.floor((initial - final) * left**3)


def phase2_progress(iteration: int, switch_iteration: int, total_timesteps: int, steps_per_iteration: int) -> float:
    """The fraction of phase 2's iterations done after `iteration` iterations in all (the run has
    ceil(total_timesteps / steps_per_iteration) of them; phase 2 started at `switch_iteration`)."""
    total_iterations = -(-total_timesteps // steps_per_iteration)
    return (iteration - switch_iteration) / max(total_iterations - switch_iteration, 1)


def budget_totals(actor: nn.Module, target_rank: int) -> tuple[int, int]:
    """`(initial, final)` totals of kept singular values: r and `target_rank` times (layers x agents)."""
    layers = svd_layers(actor).values()
    pairs = sum(layer.n_agents for layer in layers)
    return sum(layer.lora_mask.numel() for layer in layers), target_rank * pairs


@torch.no_grad()
def prune_to_budget(actor: nn.Module, optimizer: torch.optim.Optimizer, target_rank: int, progress: float) -> int:
    """Mask the kept singular values with the lowest scores (`importance x uncertainty`), over all
    agents and SVD-form layers at once, until at most `rank_budget(progress, ...)` are kept; a masked
    value and its Adam moments in `optimizer` are set to zero. Ties go to the earlier layer, agent and
    index. Returns the budget."""
    layers = list(svd_layers(actor).values())
    budget = rank_budget(progress, *budget_totals(actor, target_rank))
    masks = [layer.lora_mask.flatten() for layer in layers]
    kept = int(sum(int(m.sum()) for m in masks))
    if kept <= budget:
        return budget
    scores = torch.cat([
        torch.where(layer.lora_mask, layer.lora_importance * layer.lora_uncertainty, math.inf).flatten()
        for layer in layers
    ])
    mask = torch.cat(masks)
    mask[torch.argsort(scores, stable=True)[: kept - budget]] = False  # masked ones score inf: never chosen
    for layer, new in zip(layers, mask.split([m.numel() for m in masks]), strict=True):
        new = new.reshape(layer.lora_mask.shape)
        layer.lora_mask.copy_(new)
        layer.lora_s.masked_fill_(~new, 0.0)
        for key, moment in optimizer.state.get(layer.lora_s, {}).items():
            if key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
                moment.masked_fill_(~new, 0.0)
    return budget


def kept_ranks(actor: nn.Module) -> dict[str, dict]:
    """Per SVD-form layer, the rank each agent kept: `{layer: {"kept": (n_agents,) ints, "rank": r}}`
    in forward order (`benchmarks/policy_analysis.py` prints it from a checkpoint)."""
    return {
        name: {"kept": layer.lora_mask.sum(-1).cpu().numpy().astype(np.int64), "rank": layer.lora_rank}
        for name, layer in svd_layers(actor).items()
    }
