"""Beyond the paper: phase-2 options that the paper lists as future work, not as its method.

    --alternate K        after the switch, K iterations train the adapters with the shared backbone
                         frozen, then K the backbone with the adapters frozen, and so on
    --lora-bias          per-agent, zero-initialised deltas on the biases of the adapted layers and on the
                         actor's LayerNorm affine parameters (`add_lora(bias=True)`, sb3_lorasa/lora.py)
    --lora-critic MODE   per-agent adapters on the centralised critic's linear layers (`CriticAdapters`);
                         `frozen`: the critic's own weights stop training, `trained`: they train on
    --lora-target-rank R an AdaLoRA-style rank per agent and layer, pruned to an average of R by importance
                         (sb3_lorasa/adaptive_rank.py; its checkpoint record is checked here with the others)

Each is off by default, and with every option off phase 2 is exactly the paper's (the same
arithmetic, the same random draws). Whether any of them helps is this package's question, measured
(or not yet) in docs/phase2.md, "Beyond the paper".

Optimisers: the adapters of the actor train with a new Adam, as in the paper's phase 2; with
`--alternate` they become a second parameter group of phase 1's Adam, which keeps the backbone's
moments. Torch's Adam keeps moments and a step count per parameter and skips parameters without a
gradient, so a frozen set's state stays as it was until its next block: one Adam per parameter set,
kept across blocks, saved in every checkpoint as one optimiser state. The critic's adapters join
the critic's Adam the same way.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from sb3_lorasa.errors import ConfigError
from sb3_lorasa.lora import adapter_pair, apply_agent_linear, lora_parameters

CRITIC_MODES = ("none", "frozen", "trained")
# The options' flags (Args field names) and their off values; a checkpoint's "lora" record names each
# without its "lora_" prefix (checkpoints written before these options had none of them: all off).
OPTIONS = {"alternate": 0, "lora_bias": False, "lora_critic": "none", "lora_target_rank": 0}


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


# ---- --lora-critic ---------------------------------------------------------------------------------------


class LinearAdapter(nn.Module):
    """Per-agent deltas on one shared `nn.Linear`: agent i uses `W + (alpha / r) B_i A_i`, or `W + D_i`
    with `full_rank` (the same parameterisation, init and counts as `AgentLinear.add_lora`)."""

    def __init__(
        self, linear: nn.Linear, n_agents: int, rank: int, alpha: float, init: str, full_rank: bool
    ) -> None:
        super().__init__()
        out_features, in_features = linear.weight.shape
        device, dtype = linear.weight.device, linear.weight.dtype
        self.lora_A = self.lora_B = self.lora_delta = None
        if full_rank:
            self.lora_delta = nn.Parameter(torch.zeros(n_agents, out_features, in_features, device=device, dtype=dtype))
            self.scaling = 1.0
        else:
            lora_A, lora_B = adapter_pair(n_agents, in_features, out_features, rank, init, device, dtype)
            self.lora_A, self.lora_B = nn.Parameter(lora_A), nn.Parameter(lora_B)
            self.scaling = alpha / rank

    def agent_weight(self, weight: torch.Tensor, agents: torch.Tensor | None = None) -> torch.Tensor:
        """The shared `weight (out, in)` plus each agent's delta: `(n_agents or len(agents), out, in)`."""
        if self.lora_delta is not None:
            delta = self.lora_delta if agents is None else self.lora_delta[agents]
            return weight + delta
        lora_A, lora_B = (self.lora_A, self.lora_B) if agents is None else (self.lora_A[agents], self.lora_B[agents])
        return torch.baddbmm(weight.expand(len(lora_A), -1, -1), lora_B, lora_A, alpha=self.scaling)


class CriticAdapters(nn.Module):
    """Per-agent adapters on every `nn.Linear` of `Critic.net`; `Critic.forward` runs through this
    module's forward once it is the critic's `lora`. The critic's other modules (its LayerNorm, the
    ReLUs) are applied as they are."""

    def __init__(self, critic: nn.Module, rank: int, alpha: float, init: str, narrow_full_rank: bool) -> None:
        super().__init__()
        self.layers = nn.ModuleDict({
            name: LinearAdapter(m, critic.n_agents, rank, alpha, init, narrow_full_rank and rank >= min(m.weight.shape))
            for name, m in critic.net.named_children()
            if isinstance(m, nn.Linear)
        })

    def forward(self, critic: nn.Module, state: torch.Tensor, agents: torch.Tensor | None = None) -> torch.Tensor:
        """`Critic.forward` with each agent's column through its own weights (`apply_agent_linear`)."""
        ids = critic.agent_ids if agents is None else critic.agent_ids[agents]
        state = state.unsqueeze(-2).expand(*state.shape[:-1], len(ids), state.shape[-1])
        x = torch.cat([state, ids.expand(*state.shape[:-1], ids.shape[-1])], dim=-1)
        for name, module in critic.net.named_children():
            if name in self.layers:
                weight = self.layers[name].agent_weight(module.weight, agents)
                x = apply_agent_linear(x, weight, module.bias.expand(len(ids), -1))
            else:
                x = module(x)
        return x.squeeze(-1)


def add_critic_lora(critic: nn.Module, critic_optimizer: torch.optim.Optimizer, args: Any) -> None:
    """`--lora-critic frozen|trained` at the switch (nothing with `none`): per-agent adapters on the
    critic's linear layers with the actor's rank, alpha, init and full-rank rule (`--lora-full-rank
    narrow` gives its 64 -> 1 output layer a full-rank delta), trained at the adapters' learning rate
    as a new parameter group of `critic_optimizer`. With `frozen` the critic's own parameters stop
    training; with `trained` they train on with their Adam state. The values are unchanged (B A = 0)."""
    if args.lora_critic == "none":
        return
    if args.lora_critic == "frozen":
        for p in critic.parameters():
            p.requires_grad_(False)
    critic.lora = CriticAdapters(critic, args.rank, args.lora_alpha, args.lora_init, args.lora_full_rank == "narrow")
    critic_optimizer.add_param_group({"params": list(critic.lora.parameters()), "lr": args.lora_learning_rate})


# ---- --alternate -----------------------------------------------------------------------------------------


def phase2_actor_optimizer(
    actor: nn.Module, actor_optimizer: torch.optim.Optimizer, args: Any
) -> torch.optim.Optimizer:
    """The actor's optimiser from the switch on: a new Adam over its adapters (the paper's phase 2); with
    `--alternate`, phase 1's Adam (`actor_optimizer`, over the backbone) with the adapters as a second
    parameter group at the adapters' learning rate."""
    if not args.alternate:
        return torch.optim.Adam(lora_parameters(actor), lr=args.lora_learning_rate, eps=1e-5)
    actor_optimizer.add_param_group({"params": lora_parameters(actor), "lr": args.lora_learning_rate})
    return actor_optimizer


def alternate_block(actor: nn.Module, phase2_iteration: int, k: int) -> bool:
    """`--alternate k` in phase-2 iteration `phase2_iteration` (0 at the switch): blocks of k iterations
    train the adapters first (so the first block is the paper's phase 2), then the shared backbone,
    and so on; the other set is frozen. Returns whether this iteration trains the backbone."""
    backbone = (phase2_iteration // k) % 2 == 1
    adapters = {id(p) for p in lora_parameters(actor)}
    for p in actor.parameters():
        p.requires_grad_((id(p) in adapters) != backbone)
    return backbone


# ---- Checkpoints: a checkpoint fits only a run with the same options -------------------------------------


def options_record(args: Any) -> dict:
    """The options as a checkpoint's "lora" record keeps them."""
    return {name.removeprefix("lora_"): getattr(args, name) for name in OPTIONS}


def check_options(record: dict, args: Any, what: str) -> None:
    """Refuse, in one line, a phase-2 checkpoint (its "lora" record) made with other options than `args`:
    its adapters, optimiser groups and critic would not fit this run's."""
    for name, off in OPTIONS.items():
        saved, here = record.get(name.removeprefix("lora_"), off), getattr(args, name)
        if saved != here:
            raise ConfigError(f"{what} does not match: {flag(name)} is {saved!r} in the checkpoint, {here!r} here")


def check_resumed_options(given: Any, saved: Any, what: str) -> None:
    """`--resume` continues a run with its saved flags; an option given on the command line that the run
    was not made with (another value than its own) is refused rather than ignored."""
    for name, off in OPTIONS.items():
        asked, own = getattr(given, name), getattr(saved, name)
        if asked != off and asked != own:
            raise ConfigError(f"{what}: the run was made with {flag(name)} {own!r}, not {asked!r}; "
                              "a resumed run keeps its phase-2 options")
