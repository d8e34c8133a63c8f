"""`--preset paper`: the hyperparameters of the paper's appendix tables, as flags of the training scripts.

Each number sits in the block of the table it comes from, under that table's LaTeX label in the paper's
appendix "Hyperparameters" (tests/test_presets.py reads every one back from the paper's tables in
tests/data/paper_hyperparameters.tex). What the tables leave open comes from the authors' code
(ZBN111/ICML2025_LoRASA), each value beside the file it was read from (`AUTHORS`).

Which rows a run gets, by script (MAPPO / A2PO), `--env` and `--sharing`:
 - phase 1 is the base method: the common table (`tab:algo_common_hyperparams`), except A2PO PS, which
   has its own (`tab:a2po_hyperparams_ps`); PS+LoRA pretrains as PS, SePS+LoRA as SePS;
 - with `--sharing ps` or `seps` the preset also sets the rank and switch step of the algorithm's
   PS+LoRA / SePS+LoRA column (`tab:<algo>_lora_hyperparams`), so the run is PS+LoRA / SePS+LoRA, and
   phase 2 gets that method's own table (`tab:<algo>_hyperparams_pslora_sepslora`) through the
   `--lora-*` flags; `--rank 0` makes it the plain PS / SePS baseline, with the same phase 1.

Precedence: flags you give > the preset > the scripts' per-env defaults. On the command line the
preset's values become the flags' defaults (`preset_cli`), so any flag typed wins, even one typed
with its usual default (`--rank 0`, `--num-envs 8`). In Python, `main(Args(preset="paper", ...))`
applies the preset to every field still at its dataclass default, so a field set to anything else
wins; to force a field back to its default, `dataclasses.replace` the result of `apply_preset`. The
applied values are kept in `Args.preset_values`, so the preset is applied once: a resumed run keeps
its saved flags, and the run's metadata.json records the preset and what it set.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Any

import tyro

from sb3_lorasa.errors import ConfigError

PRESETS = ("paper",)
MAMUJOCO = ("halfcheetah2x3", "walker3x2", "ant4x2", "humanoid9|8")
SMAC = ("3s5z", "1c3s5z", "3s5z_vs_3s6z", "MMM2")
ALIASES = {"humanoid9x8": "humanoid9|8"}  # the shell-friendly name of Humanoid 9|8

# The paper's text, section "Evaluation Metrics": "All methods train for up to 12 million steps".
BUDGET = 12_000_000
BUDGET_SOURCE = "the paper's Evaluation Metrics section"

TABLES: dict[str, dict[str, Any]] = {
    # Global hyperparameters. No flag sets the network's shape (fc1, then 2 MLP layers, the GRU, 1 layer
    # after it), the head's init gain or Adam's eps: the code fixes them (tests/test_presets.py checks).
    "tab:global_hyperparams": {
        "gamma": 0.99, "gain": 0.01, "activation": "ReLU", "optimizer": "Adam", "optim eps": 1e-5,
        "MLP hidden layer": 2, "hidden layer after RNN": 1, "actor network": "RNN", "chunk length": 10,
        "max grad norm": 10.0, "hidden layer dim": 64, "num mini-batch": 1,
    },
    # Per scenario: (env steps per update ("episode length"), eval episodes, rollout threads, GAE lambda).
    "tab:mujoco_common_hyperparams": {
        "halfcheetah2x3": (4000, 10, 16, 0.93),
        "walker3x2": (4000, 10, 16, 0.93),
        "ant4x2": (4000, 10, 25, 0.93),
        "humanoid9|8": (4000, 10, 25, 0.9),
    },
    "tab:smac_common_hyperparams": {
        "3s5z": (3200, 32, 10, 0.95),
        "1c3s5z": (3200, 32, 10, 0.95),
        "3s5z_vs_3s6z": (3200, 32, 10, 0.9),
        "MMM2": (3200, 32, 10, 0.95),
    },
    # Per scenario: (clip, epochs, actor lr, critic lr, entropy coefficient).
    # MAPPO PS, NPS, MTL, SePS; A2PO NPS, MTL, SePS.
    "tab:algo_common_hyperparams": {
        "halfcheetah2x3": (0.2, 5, 3e-4, 3e-4, 0.0),
        "walker3x2": (0.2, 5, 3e-4, 3e-4, 0.0),
        "ant4x2": (0.2, 8, 3e-4, 3e-4, 0.0),
        "humanoid9|8": (0.2, 5, 3e-4, 3e-4, 0.0),
        "3s5z": (0.2, 5, 5e-4, 5e-4, 0.01),
        "1c3s5z": (0.2, 5, 5e-4, 5e-4, 0.01),
        "3s5z_vs_3s6z": (0.2, 5, 5e-4, 5e-4, 0.01),
        "MMM2": (0.2, 5, 5e-4, 5e-4, 0.01),
    },
    "tab:a2po_hyperparams_ps": {
        "halfcheetah2x3": (0.2, 5, 3e-4, 3e-4, 0.0),
        "walker3x2": (0.2, 3, 3e-4, 3e-4, 0.0),
        "ant4x2": (0.2, 3, 3e-4, 3e-4, 0.0),
        "humanoid9|8": (0.2, 3, 3e-4, 3e-4, 0.0),
        "3s5z": (0.2, 3, 5e-4, 5e-4, 0.01),
        "1c3s5z": (0.2, 3, 5e-4, 5e-4, 0.01),
        "3s5z_vs_3s6z": (0.1, 5, 5e-4, 5e-4, 0.01),
        "MMM2": (0.2, 5, 5e-4, 5e-4, 0.01),
    },
    "tab:a2po_hyperparams_pslora_sepslora": {
        "halfcheetah2x3": (0.2, 5, 3e-4, 3e-4, 0.0),
        "walker3x2": (0.2, 5, 3e-4, 3e-4, 0.0),
        "ant4x2": (0.2, 8, 3e-4, 3e-4, 0.0),
        "humanoid9|8": (0.2, 5, 3e-4, 3e-4, 0.0),
        "3s5z": (0.2, 5, 5e-4, 5e-4, 0.01),
        "1c3s5z": (0.2, 3, 5e-4, 5e-4, 0.01),
        "3s5z_vs_3s6z": (0.2, 5, 5e-4, 5e-4, 0.01),
        "MMM2": (0.2, 5, 5e-4, 5e-4, 0.01),
    },
    "tab:mappo_hyperparams_pslora_sepslora": {
        "halfcheetah2x3": (0.2, 5, 3e-4, 3e-4, 0.0),
        "walker3x2": (0.2, 5, 3e-4, 3e-4, 0.0),
        "ant4x2": (0.2, 8, 3e-4, 3e-4, 0.0),
        "humanoid9|8": (0.2, 5, 3e-4, 3e-4, 0.0),
        "3s5z": (0.2, 5, 3e-4, 3e-4, 0.01),
        "1c3s5z": (0.2, 5, 3e-4, 3e-4, 0.01),
        "3s5z_vs_3s6z": (0.05, 5, 3e-4, 3e-4, 0.001),
        "MMM2": (0.05, 5, 3e-4, 3e-4, 0.001),
    },
    # Per scenario: ((rank, checkpoint) of PS+LoRA, (rank, checkpoint) of SePS+LoRA or None for N/A).
    "tab:a2po_lora_hyperparams": {
        "halfcheetah2x3": ((8, 3_000_000), None),
        "walker3x2": ((8, 2_000_000), (8, 2_000_000)),
        "ant4x2": ((8, 4_000_000), (8, 4_000_000)),
        "humanoid9|8": ((16, 3_000_000), None),
        "3s5z": ((8, 200_000), (8, 300_000)),
        "1c3s5z": ((8, 500_000), (8, 100_000)),
        "3s5z_vs_3s6z": ((16, 2_000_000), (16, 5_000_000)),
        "MMM2": ((8, 2_000_000), (16, 2_000_000)),
    },
    "tab:mappo_lora_hyperparams": {
        "halfcheetah2x3": ((8, 100_000), None),
        "walker3x2": ((8, 2_000_000), (8, 7_000_000)),
        "ant4x2": ((8, 4_000_000), (8, 4_000_000)),
        "humanoid9|8": ((16, 1_000_000), None),
        "3s5z": ((8, 200_000), (8, 200_000)),
        "1c3s5z": ((8, 500_000), (8, 500_000)),
        "3s5z_vs_3s6z": ((8, 4_000_000), (8, 4_000_000)),
        "MMM2": ((8, 7_000_000), (8, 6_000_000)),
    },
}

# Where the tables are silent: the authors' code (ZBN111/ICML2025_LoRASA), file by file.
AUTHORS = {
    # --eval_interval 50 (in iterations; no config or run script changes it): 200k env steps on
    # MaMuJoCo, 160k on SMAC.
    "eval_iterations": (50, "authors' onpolicy/config.py"),
    # cal_value_loss: max(huber(R - v), huber(R - v_clipped)), v clipped with the PPO clip_param;
    # --huber_delta 10, --use_clipped_value_loss True.
    "value_clip": ("clip-coef", "authors' onpolicy/algorithms/r_mappo/r_mappo.py"),
    "huber_delta": (10.0, "authors' onpolicy/config.py"),
    # mappo_update: one ratio per action dim, each clipped, the clipped terms summed (MAPPO, both phases;
    # on SMAC the log-prob of the one discrete action is its only "dim").
    "ratio": ("per-dim", "authors' onpolicy/algorithms/r_mappo/r_mappo.py"),
    # A = 0, B kaiming-uniform; a layer with r >= min(in, out) gets a full-rank zero delta (scaling 1).
    "lora_init": ("authors", "authors' onpolicy/algorithms/utils/lora/lora_v3/linear.py"),
    "lora_full_rank": ("narrow", "authors' onpolicy/algorithms/utils/lora/lora_v3/linear.py"),
    # MLPLayer and the GRU's RNNLayer: a LayerNorm after every hidden layer's ReLU (fc1, fc2, fc3, fc6), besides
    # the input's and the GRU output's (both envs; no config flag turns them off). Measured on walker3x2 PS
    # at 3M, 3 seeds (docs/reproducing.md, "Where our PS stands at the preset").
    "layer_norm": ("every-layer", "authors' onpolicy/algorithms/utils/lora/lora_v3/mlp.py, rnn.py"),
    # R_Critic: MLPBase, RNNLayer and v_out on the centralised input, recurrent whenever the actor is
    # (use_recurrent_policy), in both algorithms. Measured on walker3x2 PS at 3M (docs/reproducing.md).
    "critic": ("recurrent", "authors' onpolicy/algorithms/r_mappo/algorithm/r_actor_critic.py"),
    # --loop_order agent in run_scripts/MUJOCO/*.sh, ppo in run_scripts/SMAC/*.sh (A2PO).
    "loop_order": ({True: "agent", False: "ppo"}, "authors' run_scripts/MUJOCO/*.sh, SMAC/*.sh"),
}


def paper_key(env: str) -> str:
    """The paper's scenario for an env name; a one-line ConfigError for an env the tables lack."""
    key = ALIASES.get(env, env)
    if key not in MAMUJOCO + SMAC:
        raise ConfigError(f"--preset paper: the paper's tables have no row for --env {env}; they cover "
                          f"{', '.join(MAMUJOCO + SMAC)}")
    return key


def paper_flags(algo: str, env: str, sharing: str) -> dict[str, tuple[Any, str]]:
    """The flags `--preset paper` sets for this script, env and `--sharing`: name -> (value, source)."""
    key = paper_key(env)
    mujoco = key in MAMUJOCO
    flags: dict[str, tuple[Any, str]] = {}

    def put(source: str, **values: Any) -> None:
        flags.update({name: (value, source) for name, value in values.items()})

    put(BUDGET_SOURCE, total_timesteps=BUDGET)
    table = "tab:global_hyperparams"
    g = TABLES[table]
    put(table, gamma=g["gamma"], num_minibatches=g["num mini-batch"], chunk_len=g["chunk length"],
        hidden_size=g["hidden layer dim"], max_grad_norm=g["max grad norm"])
    table = "tab:mujoco_common_hyperparams" if mujoco else "tab:smac_common_hyperparams"
    steps, eval_episodes, threads, gae_lambda = TABLES[table][key]
    put(table, num_envs=threads, num_steps=steps // threads, gae_lambda=gae_lambda, eval_episodes=eval_episodes)
    table = "tab:a2po_hyperparams_ps" if (algo, sharing) == ("a2po", "ps") else "tab:algo_common_hyperparams"
    clip, epochs, actor_lr, critic_lr, ent_coef = TABLES[table][key]
    if actor_lr != critic_lr:  # phase 1 has one --learning-rate for both
        raise ValueError(f"{table} {key}: actor lr {actor_lr} != critic lr {critic_lr}")
    put(table, clip_coef=clip, update_epochs=epochs, learning_rate=actor_lr, ent_coef=ent_coef)

    every, source = AUTHORS["eval_iterations"]
    put(source, eval_interval=every * steps, huber_delta=AUTHORS["huber_delta"][0])
    put(AUTHORS["value_clip"][1], value_clip=AUTHORS["value_clip"][0])
    put(AUTHORS["layer_norm"][1], layer_norm=AUTHORS["layer_norm"][0])
    put(AUTHORS["critic"][1], critic=AUTHORS["critic"][0])
    if algo == "mappo" and mujoco:
        put(AUTHORS["ratio"][1], ratio=AUTHORS["ratio"][0])
    if algo == "a2po":
        orders, source = AUTHORS["loop_order"]
        put(source, loop_order=orders[mujoco])

    if sharing in ("ps", "seps"):
        table = f"tab:{algo}_lora_hyperparams"
        column = TABLES[table][key][0 if sharing == "ps" else 1]
        if column is not None:  # N/A: the paper has no SePS+LoRA there, and the preset no phase 2
            rank, switch_step = column
            put(table, rank=rank, switch_step=switch_step)
            table = f"tab:{algo}_hyperparams_pslora_sepslora"
            clip, epochs, actor_lr, critic_lr, ent_coef = TABLES[table][key]
            put(table, lora_clip_coef=clip, lora_update_epochs=epochs, lora_learning_rate=actor_lr,
                lora_critic_learning_rate=critic_lr, lora_ent_coef=ent_coef)
            put(AUTHORS["lora_init"][1], lora_init=AUTHORS["lora_init"][0], lora_full_rank=AUTHORS["lora_full_rank"][0])
    return flags


def preset_flags(args: Any, algo: str) -> dict[str, tuple[Any, str]]:
    """The flags `args.preset` sets for `args.env` and `args.sharing`: name -> (value, source)."""
    if args.preset not in PRESETS:
        raise ConfigError(f"--preset: unknown {args.preset!r}; choose from {', '.join(PRESETS)}")
    return paper_flags(algo, args.env, args.sharing)


def apply_preset(args: Any, algo: str) -> Any:
    """`args` with its preset applied to every field still at its dataclass default (the Python rule),
    and `preset_values` recording what it set; unchanged without a preset or once applied."""
    if args.preset is None or args.preset_values is not None:
        return args
    defaults = {f.name: f.default for f in dataclasses.fields(args)}
    values = {name: value for name, (value, _) in preset_flags(args, algo).items()
              if getattr(args, name) == defaults[name]}
    return dataclasses.replace(args, **values, preset_values=values)


def preset_cli(args_type: type, algo: str, default_env: str, argv: list[str] | None = None) -> Any:
    """`tyro.cli(args_type)` where `--preset`'s values are the defaults, so that every flag given wins
    (and `--preset paper --env MMM2 --help` shows them). Not with --resume (its saved flags decide) or
    --eval-only. A bad preset or env ends in one `error:` line."""
    argv = sys.argv[1:] if argv is None else argv
    first = argparse.ArgumentParser(add_help=False)
    for name in ("--preset", "--env", "--sharing", "--resume"):
        first.add_argument(name)
    first.add_argument("--eval-only", action="store_true")
    known, _ = first.parse_known_args(argv)
    if not known.preset or known.resume or known.eval_only:
        return tyro.cli(args_type, args=argv)
    base = args_type(preset=known.preset, env=known.env or default_env, sharing=known.sharing or "ps")
    try:
        flags = preset_flags(base, algo)
    except ConfigError as err:
        sys.exit(f"error: {err}")
    values = {name: value for name, (value, _) in flags.items()}
    args = tyro.cli(args_type, args=argv, default=dataclasses.replace(base, **values))
    return dataclasses.replace(args, preset_values={k: v for k, v in values.items() if getattr(args, k) == v})


def describe(args: Any, algo: str) -> str:
    """The run's preset as one compact block: what it set, table by table, and what flags overrode."""
    flags = preset_flags(args, algo)
    by_source: dict[str, list[str]] = {}
    overridden = []
    for name, (value, source) in flags.items():
        if name in args.preset_values:
            by_source.setdefault(source, []).append(f"{name}={value}")
        else:
            overridden.append(f"{name}={getattr(args, name)} (preset {value})")
    lines = [f"--preset {args.preset} ({algo}, {args.env}, --sharing {args.sharing}):"]
    lines += [f"  {source}: {' '.join(items)}" for source, items in by_source.items()]
    if overridden:
        lines.append(f"  given flags instead: {' '.join(overridden)}")
    return "\n".join(lines)
