"""A checkpoint on another map: a PS backbone trained on one combat map, run on a bigger one.

A PS network does not depend on the agent count: its weights are `(1, out, in)`, the same for 3
agents or 8, once the inputs have the same sizes. The combat maps get those with a padded layout
(`--max-allies` / `--max-enemies`, `envs.combat.CombatEnv`) and the one-hot agent id with a fixed
width (`--agent-id-width`). What does depend on the agent count are buffers, not weights: the ids
(`agent_ids`, `(n_agents, width)`) and the group tables (`group_of_agent`, all zeros for PS), and
those are rebuilt for the new map. Per-agent tables (NPS, MTL, SePS) and adapters do not move.

    check_fits(checkpoint["arch"], architecture(...), "--pretrained RUN")   # one-line ConfigError
    load_pretrained(checkpoint, architecture(...), "--pretrained RUN", actor, critic, ...)
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from torch import nn

from sb3_lorasa.checkpoints import check_compatible, load_backbone
from sb3_lorasa.errors import ConfigError

# What may differ between the map a PS checkpoint was trained on and the map it runs on.
ACROSS_MAPS = ("env", "n_agents")
# Buffers whose shape follows the agent count; a checkpoint's are replaced by the new map's.
AGENT_BUFFERS = ("agent_ids", "group_of_agent")
PAD_FLAGS = "--max-allies / --max-enemies / --agent-id-width"


def check_id_width(width: int | None, n_agents: int) -> None:
    """`--agent-id-width`: None, 0 or at least the env's agent count."""
    if width is not None and width != 0 and not n_agents <= width:
        raise ConfigError(f"--agent-id-width ({width}) must be 0 (no id) or at least the env's {n_agents} agents")


def check_fits(meta: dict, expected: dict, what: str) -> None:
    """Refuse a checkpoint (its `arch` record, `meta`) that does not fit this run (`expected`).

    On the checkpoint's own env this is `check_compatible`. On another env (a backbone moved to
    another map) everything but the env and the agent count must match: the observation, state and
    action sizes, the type one-hot, the agent id width, the network; and both runs must be PS."""
    if meta.get("env") == expected["env"]:
        check_compatible(meta, expected, what)
        return
    if meta.get("sharing") != "ps" or expected["sharing"] != "ps":
        raise ConfigError(
            f"{what}: a checkpoint of {meta.get('env')} runs on {expected['env']} only with --sharing ps "
            f"(it has {meta.get('sharing')}, this run {expected['sharing']}): other sharing modes keep per-agent tables"
        )
    meta = {"agent_id_width": meta.get("n_agents"), **meta}  # checkpoints before --agent-id-width
    for key, value in expected.items():
        if key not in ACROSS_MAPS and key in meta and meta[key] != value:
            raise ConfigError(
                f"{what} (trained on {meta['env']}) does not fit {expected['env']}: {key} is {meta[key]!r} there, "
                f"{value!r} here; give both maps the same sizes with {PAD_FLAGS}"
            )


def with_own_agent_buffers(weights: dict, module: nn.Module) -> dict:
    """`weights` (a state dict) with the buffers that follow the agent count (`AGENT_BUFFERS`) taken
    from `module`. On the checkpoint's own env and architecture they are the same anyway."""
    own = {k: v for k, v in module.state_dict().items() if k.rsplit(".", 1)[-1] in AGENT_BUFFERS}
    return {**weights, **own}


def load_pretrained(
    checkpoint: dict,
    expected: dict,
    what: str,
    actor: nn.Module,
    critic: nn.Module,
    value_norm: Any,
    critic_optimizer: Any,
    critic_mode: str = "transfer",
) -> None:
    """`--pretrained`: check that the phase-1 `checkpoint` fits (`check_fits`), load its actor
    weights and, with `critic_mode` "transfer", its critic, the critic's optimiser and the value
    normaliser ("fresh" keeps the new ones). The actor's optimiser is left to the caller."""
    check_fits(checkpoint["arch"], expected, what)
    if checkpoint["phase"] != 1:
        raise ConfigError(f"{what}: expected a phase-1 (no adapters) checkpoint")
    load_backbone(actor, with_own_agent_buffers(checkpoint["actor"], actor), what)
    if critic_mode == "transfer":
        critic.load_state_dict(with_own_agent_buffers(checkpoint["critic"], critic))
        value_norm.load_state_dict(checkpoint["value_norm"])
        critic_optimizer.load_state_dict(checkpoint["critic_optimizer"])


def eval_args(args: Any, saved: Any) -> Any:
    """The flags `--eval-only` evaluates with: the checkpoint's (`saved`, a script's `Args`), on
    `--env` where given, with `--max-allies` / `--max-enemies` where given (else the checkpoint's)."""
    return replace(
        saved,
        env=saved.env if args.env is None else args.env,
        max_allies=saved.max_allies if args.max_allies is None else args.max_allies,
        max_enemies=saved.max_enemies if args.max_enemies is None else args.max_enemies,
    )
