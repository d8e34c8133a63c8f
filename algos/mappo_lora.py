"""Recurrent MAPPO with LoRASA: parameter-sharing pretraining, then per-agent low-rank adapters.

    python algos/mappo_lora.py --env walker3x2 --rank 8          # PS, then PS+LoRA after --switch-step
    python algos/mappo_lora.py --env 3m --rank 0                  # plain PS (+ agent id)
    python algos/mappo_lora.py --env 2s3z --sharing nps           # one network per agent
    python algos/mappo_lora.py --eval-only --checkpoint runs/<run>  # merged adapters, deterministic
    python algos/mappo_lora.py --env 3m --max-allies 8 --max-enemies 8 --agent-id-width 8 --rank 0   # 8m's sizes
    python algos/mappo_lora.py --env 8m --agent-id-width 8 --rank 8 --pretrained runs/<that run>  # 3m -> 8m [1]

Implementation details (the numbers mark the code below):
 [1] Actor fc1 -> fc2 -> fc3 -> GRU -> fc6 -> head, hidden 64, ReLU, LayerNorm on the input and
     after the GRU (`--layer-norm every-layer`: after every hidden layer too, as the authors' code), orthogonal
     init with gain 0.01 on the head; every layer is an `AgentLinear`, so PS / NPS / MTL are group
     tables of the same layers (sb3_lorasa/networks.py). The actor appends a one-hot agent id,
     padded with zeros to `--agent-id-width` (0: none). A PS backbone moves to another combat map
     of the same sizes (`--max-allies` / `--max-enemies` pad the layout; sb3_lorasa/transfer.py):
     `--pretrained` of it gives each agent there a fresh adapter, `--eval-only --env` runs it zero-shot.
 [2] Centralised critic on [global state, one-hot agent id], shared by all agents, with value
     normalisation (the critic predicts normalised values; GAE uses denormalised ones). By default an
     MLP on the state, so a rollout's values come in one batched pass after the rollout; `--critic
     recurrent` is the authors' critic, the actor's layers and GRU on the same input, whose values
     come step by step with its hidden state and which trains on the actor's chunks.
 [3] Continuous actions: the paper code's head (its `gaussian_version: 3`). The mean comes from
     `head.mean`; the std is state-independent, std = 0.5 * sigmoid(p), one p per action dim
     (per group for NPS / MTL / SePS), starting at p = 1 (std 0.37). In phase 2 each agent gets its
     own adapter on p, like on every weight: a full-rank delta by default, see [9]
     (sb3_lorasa/networks.py `GaussianHead`). Our first
     head gave a state-dependent log-std; with no entropy bonus it collapsed to std 0.08 and
     Walker 3x2 stalled near a return of 120. The Gaussian is over the pre-squash action u, and
     the buffer stores u: with --squash-actions the env gets tanh(u) rescaled to its bounds, with
     --no-squash-actions it gets u clipped to them. Storing u needs no atanh of saturated
     actions, and the tanh Jacobian of the squashed log-prob does not depend on the policy, so it
     cancels in PPO's ratio: the loss uses log N(u) (tests/test_gaussian_head.py checks this
     against SB3's squashed distribution). The entropy is that of N(u). Squashing is the
     default by a side-by-side measurement (MAPPO PS, seeds 1 and 2, greedy eval at 500k steps):
     halfcheetah2x3 tanh 704 / 1033 vs clip 693 / 894; walker3x2 tanh 472 / 509 vs clip 423 / 154
     (`python algos/mappo_lora.py --env ENV --seed S [--no-squash-actions]`, read at 500k).
     Discrete actions: masked categorical (masked in sampling, log-prob and entropy).
 [4] Rollouts store the GRU state each agent had before each step; the state resets at episode starts.
 [5] Proper time limits: on truncation the reward is bootstrapped with gamma * V(final state),
     then SB3's RolloutBuffer computes GAE (agents are folded into its env axis).
 [6] Advantages are normalised over alive agents only; dead agents are excluded from every loss.
 [7] Recurrent training on chunks of `chunk_len` steps starting from the stored hidden states.
 [8] Clipped surrogate + entropy bonus; value loss max(huber(R - v), huber(R - v_clipped)) on
     normalised returns; separate Adam optimisers and separate grad-norm clipping for actor/critic.
 [9] LoRASA switch: at `switch_step` (with `auto`: after the eval where sb3_lorasa/switch.py's
     rule fires) the actor backbone is frozen and per-agent adapters are added
     (B A = 0, so the policy is unchanged: the max output difference is logged); a new optimiser
     trains only the adapters, while the critic and the value normaliser carry on. Each agent's
     adapters get gradients only from that agent's samples, because the agent axis is kept.
     The adapters follow the authors' code: A = 0 and B ~ U(+-1/sqrt(r)) (`--lora-init authors`),
     the PS learning rate, and on MaMuJoCo the narrow layers (the std parameter, the mean head)
     train a full-rank zero-initialised delta with scaling 1 (`--lora-full-rank narrow`); the
     loralib choice (A random, B = 0, rank-r products everywhere) let the std adapter collapse the
     entropy (measured in docs/phase2.md).
     The logs show each agent's entropy and std and each layer's adapter norm.
[10] Evaluation merges the adapters into per-agent weights (paper Algorithm 3) and acts greedily.
[11] Checkpoints are folders written atomically; `--resume` restores models, optimisers, value
     normaliser, RNG states, counters and (with any --vec-env but subproc) the envs themselves,
     so a resumed run continues exactly (envs that pickle as their constructor arguments, as
     PettingZoo's own do, start new episodes). backbone.pt / adapters.pt hold only tensors and plain
     data, read with torch.load(weights_only=True); only `--resume` unpickles the envs (envs.pkl),
     so resume only your own runs. The run folder's metadata.json and every checkpoint record the
     flags, package versions, git commit and hardware; resume / pretrained warn when versions differ.
[12] SePS (`--sharing seps`): before training, agents are clustered from the transitions of a
     random policy (sb3_lorasa/seps.py), one network per cluster (`n_groups = k`); the clusters are
     logged and saved in the checkpoint, and resumed / pretrained runs reuse them.
[17] Beyond the paper (sb3_lorasa/beyond.py, docs/phase2.md "Beyond the paper"; off by default, this
     package's question, not the paper's method): `--alternate K` trains the adapters for K iterations
     after the switch, then the shared backbone for K with the adapters frozen, and so on (phase 1's
     Adam keeps the backbone's moments, the adapters join it as a second parameter group);
     `--lora-bias` adds per-agent deltas on the biases and the LayerNorm affine parameters;
     `--lora-critic frozen|trained` gives the critic per-agent adapters, its own weights frozen or
     trained on. Every delta starts at zero, so policy and values are unchanged at the switch.
     `--lora-target-rank R`: AdaLoRA's SVD-form adapters, pruned by importance to a mean rank R.

Where the MaMuJoCo path still differs from the paper's code (ZBN111/ICML2025_LoRASA, its MuJoCo
configs), on purpose or untested; none of these was changed without a measurement. `--preset paper`
(sb3_lorasa/presets.py) closes the first three; the others hold under it too:
 - PPO ratio: one ratio per agent from the log-prob summed over action dims (PPO, CleanRL, SB3);
   theirs clips a ratio per action dim and sums the clipped terms, which allows larger steps
   (`--ratio per-dim`, in both phases; measured in phase 2 only, docs/phase2.md).
 - Rollout: 8 envs x 250 steps = 2000 env steps per update (theirs 16 x 250; Ant 25 x 160), the
   paper's 5 epochs (Ant 8, from the paper's appendix; their configs use 5 / 3 / 3 epochs on
   HalfCheetah / Walker / Ant), and 4 minibatches per epoch where they use 1 (measured:
   docs/results.md). That is far more updates per env step than theirs, which a 1M-step budget
   needs: they train for 12M.
 - Value clip: `--value-clip` 0.2 in both phases; theirs clips the value with the PPO clip of the
   run, which the paper's PS+LoRA tables set to 0.05 on MMM2 and 3s5z_vs_3s6z (`--value-clip
   clip-coef`, with phase 2's own `--lora-clip-coef`, `--lora-ent-coef`, `--lora-update-epochs`
   and `--lora-critic-learning-rate`).
 - Networks: LayerNorm on the input and after the GRU only (theirs after every hidden layer too:
   `--layer-norm every-layer`); an MLP critic (theirs recurrent, like the actor: `--critic
   recurrent`). `--preset paper` sets both, measured in docs/reproducing.md.
 - Observations: gymnasium-robotics' defaults, whose local observations include the root's
   position and velocity (theirs omit them), on MuJoCo v5 (theirs v2 through mujoco-py).
 - Value normalisation: one running mean / variance for all agents, updated once per rollout
   (theirs one exponential average per agent, updated every minibatch); time limits bootstrap
   gamma * V(final state) (theirs zero the advantage of the truncated step).
 - Phase 2 trains all adapters with one Adam optimiser and carries the critic, its optimiser and
   the value normaliser over from phase 1 (theirs restart them in a new run). Its learning rate is
   the PS rate, as theirs (`--lora-learning-rate`); at the switch the critic moves to
   `--lora-critic-learning-rate` (default: the PS rate).
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a file from a source checkout

import numpy as np
import torch
import torch.nn.functional as F
import tyro
from tqdm import tqdm

from sb3_lorasa.adaptive_rank import orthogonality_penalty, phase2_progress, prune_to_budget, update_importance
from sb3_lorasa.beyond import add_critic_lora, alternate_block, phase2_actor_optimizer
from sb3_lorasa.buffer import MultiAgentRolloutBuffer
from sb3_lorasa.checkpoints import load_checkpoint, writing
from sb3_lorasa.cli import GracefulInterrupt, run_cli
from sb3_lorasa.distributions import action_distribution, action_log_probs, flat_actions, sample_actions
from sb3_lorasa.errors import ConfigError, NonFiniteLoss
from sb3_lorasa.evaluation import evaluate
from sb3_lorasa.lora import add_lora
from sb3_lorasa.networks import ACTOR_LAYERS, Critic, RecurrentCritic, ValueNormalizer, full_rank_layers
from sb3_lorasa.presets import apply_preset, describe, preset_cli
from sb3_lorasa.provenance import run_metadata, warn_version_changes
from sb3_lorasa.run import (
    architecture,
    close_run,
    critic_start_state,
    eval_only,
    final_state_value,
    find_clusters,
    make_actor,
    open_env,
    open_run,
    record_iteration,
    restore_training_state,
    resumed_flags,
    rollout_values,
    save_training_state,
    seed_everything,
    show_progress,
    start_envs,
    start_progress,
)
from sb3_lorasa.switch import switch_due, switch_metric
from sb3_lorasa.transfer import check_id_width, load_pretrained
from sb3_lorasa.vec_envs import to_env_actions

ALGO = "mappo"
DEFAULT_ENV = "walker3x2"


@dataclass
class Args:
    # ---- Env and budget ------------------------------------------------------------------------------
    env: str | None = None
    """env name (default walker3x2; with --eval-only, the checkpoint's): a MaMuJoCo scenario (halfcheetah2x3,
    ant4x2, walker3x2, humanoid9|8), a combat map (3m, 8m, 2s3z, 3s5z, 1c3s5z, 3s5z_vs_3s6z, MMM, MMM2),
    mamujoco:<Scenario>-<conf>, or package.module:factory"""
    preset: Literal["paper"] | None = None
    """paper: the paper's appendix tables for --env (its MaMuJoCo scenarios and SMAC maps), this script and
    --sharing, in both phases, 12M steps (sb3_lorasa/presets.py; the values: docs/flags.md); with --sharing
    ps / seps the run is PS+LoRA / SePS+LoRA at the table's rank and switch step, --rank 0 the baseline.
    Flags you give win; `--preset paper --env MMM2 --help` shows the preset's values as the defaults"""
    seed: int = 1
    """seed of the run (torch, numpy, python and the envs)"""
    total_timesteps: int | None = None
    """env steps of the whole run, both phases (default: 1e6 MaMuJoCo, 5e5 combat)"""
    num_envs: int = 8
    """parallel environments"""
    # ---- PPO [5] [6] [8] -----------------------------------------------------------------------------
    num_steps: int | None = None
    """steps per env per rollout, a multiple of --chunk-len (default: 250 MaMuJoCo, 100 combat)"""
    learning_rate: float | None = None
    """Adam learning rate of actor and critic (default: 3e-4 MaMuJoCo, 5e-4 combat)"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float | None = None
    """GAE lambda (default: 0.93 MaMuJoCo, 0.9 Humanoid, 0.95 combat, 0.9 3s5z_vs_3s6z)"""
    num_minibatches: int | None = None
    """minibatches per epoch (default: 4 MaMuJoCo, 1 combat; the paper uses 1 with 16-32x larger rollouts)"""
    update_epochs: int | None = None
    """epochs per update (default: 5, Ant 8)"""
    clip_coef: float = 0.2
    """surrogate clipping coefficient"""
    ratio: Literal["joint", "per-dim"] = "joint"
    """continuous actions, both phases: one PPO ratio per agent over its joint action, or one ratio per
    action dim, each clipped, the clipped terms summed (the authors' MuJoCo MAPPO) [8]"""
    ent_coef: float | None = None
    """entropy bonus (default: 0 MaMuJoCo, 0.01 combat)"""
    value_clip: float | Literal["clip-coef"] = 0.2
    """value clipping range (normalised values); clip-coef: the surrogate's clip of the phase (the authors' code)"""
    huber_delta: float = 10.0
    """Huber loss delta of the value loss"""
    max_grad_norm: float = 10.0
    """gradient-norm clip, applied to actor and critic separately"""
    # ---- Recurrence and networks [1] [3] [7] ---------------------------------------------------------
    chunk_len: int = 10
    """length of the recurrent training chunks"""
    hidden_size: int = 64
    """width of actor and critic"""
    layer_norm: Literal["input-gru", "every-layer"] = "input-gru"
    """actor LayerNorms: on the input and after the GRU, or also after every hidden layer as the authors' code [1]"""
    critic: Literal["mlp", "recurrent"] = "mlp"
    """mlp: LayerNorm and 2 layers on [state, id]; recurrent: the authors' critic, the actor's layers (its
    --layer-norm) and GRU on [state, id], trained on the same chunks [2]"""
    squash_actions: bool = True
    """continuous actions: send tanh(u) rescaled to the env's bounds (else u clipped to them) [3]"""
    # ---- Sharing / SePS [1] [12] ---------------------------------------------------------------------
    sharing: Literal["ps", "nps", "mtl", "seps"] = "ps"
    """ps: one network for all agents (+ agent id); nps: one per agent; mtl: shared trunk, per-agent head;
    seps: one network per cluster of agents [12]"""
    seps_k: int | None = None
    """number of SePS clusters (default: chosen by silhouette score)"""
    # ---- LoRASA phase 2 [9] --------------------------------------------------------------------------
    rank: int = 0
    """LoRA rank of the per-agent adapters (0: no adapters, plain --sharing)"""
    lora_alpha: float | None = None
    """adapter scale alpha (scaling = alpha / rank; default: alpha = rank)"""
    lora_learning_rate: float | None = None
    """Adam learning rate of the adapters in phase 2 (default None: the PS learning rate, as the authors'
    code: 3e-4 on MaMuJoCo, 5e-4 on combat maps)"""
    lora_critic_learning_rate: float | None = None
    """Adam learning rate of the critic in phase 2 (default None: --learning-rate; the paper's PS+LoRA tables
    give 3e-4 on SMAC maps, where PS uses 5e-4)"""
    lora_clip_coef: float | None = None
    """surrogate clipping coefficient in phase 2 (default None: --clip-coef)"""
    lora_ent_coef: float | None = None
    """entropy bonus in phase 2 (default None: --ent-coef)"""
    lora_update_epochs: int | None = None
    """epochs per update in phase 2 (default None: --update-epochs)"""
    lora_init: Literal["peft", "authors"] | None = None
    """adapter init, both B A = 0: peft: A ~ U(+-1/sqrt(in)), B = 0 (loralib / PEFT); authors: A = 0,
    B ~ U(+-1/sqrt(rank)) (the paper's code; the default) [9]"""
    lora_full_rank: Literal["none", "std", "narrow"] | None = None
    """where a full-rank, zero-initialised delta (scaling 1) replaces the rank-r product: none; std: the
    std parameter only; narrow: every layer with rank >= min(in, out), as the authors' code (the std
    and a MaMuJoCo mean head). Default: narrow on MaMuJoCo, none on combat maps [9]"""
    switch_step: int | Literal["auto"] | None = None
    """env step at which PS pretraining stops and adapter fine-tuning starts (default: the paper's
    switch point as a fraction of its budget, times --total-timesteps, but at least 30%); auto:
    after the first eval where the smoothed eval metric stands at >= 80% of its best gain so far and
    its recent slope is <= half its steepest, between 10% and 70% of the budget (sb3_lorasa/switch.py)"""
    lora_layers: tuple[str, ...] = ACTOR_LAYERS
    """actor layers that get adapters (for the placement ablation)"""
    # ---- Beyond the paper: phase-2 options it names as future work [17] -----------------------------------
    alternate: int = 0
    """after the switch, blocks of this many iterations train the adapters (the shared backbone frozen), then
    the backbone (the adapters frozen), and so on, each set with its own Adam moments (0: adapters only) [17]"""
    lora_bias: bool = False
    """phase 2 also trains per-agent, zero-initialised deltas on the biases of the adapted layers and on the
    actor's LayerNorm affine parameters (obs_norm, gru_norm) [17]"""
    lora_critic: Literal["none", "frozen", "trained"] = "none"
    """per-agent adapters on the critic's layers in phase 2, with the actor's rank, init, full-rank rule and
    learning rate; frozen: the critic's own weights stop training; trained: they train on [17]"""
    lora_target_rank: int = 0
    """AdaLoRA-style rank per agent and layer (0: off, the paper's fixed rank): every actor layer with --rank <
    min(in, out) gets a delta P diag(s) Q of rank --rank, whose least important singular values are masked on a
    schedule over phase 2 down to a total of this many per layer and agent, shared by all agents and layers
    (sb3_lorasa/adaptive_rank.py) [17]"""
    lora_orth_coef: float = 0.1
    """with --lora-target-rank: coefficient of the orthogonality penalty ||P^T P - I||^2 + ||Q Q^T - I||^2 in the
    actor loss (AdaLoRA's 0.1) [17]"""
    # ---- Transfer: a pretrained backbone, on its map or another one [1] ------------------------------
    pretrained: str | None = None
    """start from this PS run or checkpoint, loaded as weights only (a checkpoint from anyone is safe):
    with --rank > 0 phase 2 starts at once (the paper's two-step recipe); with --rank 0 phase 1 starts
    from its weights and trains all of them (fine-tuning, with a new actor optimiser). Its env may be
    another combat map with the same observation, state and action sizes and agent id width (see
    --max-allies, --max-enemies, --agent-id-width; --sharing ps only): every agent there starts from
    the shared policy (with --rank > 0, with a fresh adapter of its own)"""
    # transfer against fresh, measured across maps (MAPPO): docs/transfer.md
    pretrained_critic: Literal["transfer", "fresh"] = "transfer"
    """with --pretrained: transfer loads its critic, the critic's optimiser and the value normaliser;
    fresh starts them anew"""
    max_allies: int | None = None
    """combat maps: pad the observation, state and action layout to this many allies (absent units are
    all zeros), so that maps of one family share their sizes (3m and 8m at 8 / 8; default: the map's own)"""
    max_enemies: int | None = None
    """combat maps: pad the layout to this many enemies (their attack actions are always masked off)"""
    agent_id_width: int | None = None
    """width of the one-hot agent id of actor and critic (default: the number of agents); a larger width
    pads it with zeros, so the networks fit maps with up to that many agents; 0: no id (agents are then
    told apart by their own features, such as the unit type)"""
    # ---- Eval, checkpoints, resume [10] [11] ---------------------------------------------------------
    eval_interval: int = 50_000
    """evaluate every this many env steps (0: only at the end)"""
    eval_episodes: int = 10
    """deterministic evaluation episodes"""
    save_interval: int = 10
    """save a checkpoint every this many iterations (and at the end and on Ctrl-C)"""
    resume: str | None = None
    """continue this run dir with its saved flags (only --total-timesteps may change, to extend it);
    this unpickles the saved envs, which can run code: resume only your own runs"""
    eval_only: bool = False
    """only evaluate --checkpoint (adapters merged) and exit; on --env if given (a PS checkpoint of
    another map with the same sizes: zero-shot transfer), with --max-allies / --max-enemies from the
    flags or else from the checkpoint"""
    checkpoint: str | None = None
    """run dir or checkpoint folder for --eval-only (loaded as weights only, safe from anyone)"""
    capture_gif: bool = False
    """with --eval-only: write a GIF of the first episode (MuJoCo needs MUJOCO_GL=egl or osmesa)"""
    # ---- Runtime -------------------------------------------------------------------------------------
    vec_env: Literal["auto", "numba", "numpy", "dummy", "subproc"] = "auto"
    """auto: numba (all envs in one compiled call) for combat maps, numpy (all envs' actions and observations
    in one numpy call each) for MaMuJoCo, else dummy; or SB3's dummy / subproc"""
    device: Literal["cpu", "cuda"] = "cpu"
    """torch device"""
    torch_deterministic: bool = True
    """torch.backends.cudnn.deterministic"""
    threads: int = 1
    """torch CPU threads (small networks run fastest on one)"""
    compile: bool = False
    """torch.compile the actor's forward in the update (opt-in: slower on CPU, docs/benchmarks.md)"""
    progress_bar: bool = True
    """show a progress bar (otherwise SB3's logger prints a table per iteration)"""
    track: bool = False
    """log to Weights & Biases (needs `pip install wandb`)"""
    wandb_project_name: str = "sb3-lorasa"
    """W&B project"""
    runs_dir: str = "runs"
    """where run folders go"""
    run_name: str | None = None
    """run folder name (default: <env>__<algo>__<method>__<seed>__<time>)"""
    preset_values: tyro.conf.Suppress[dict[str, Any] | None] = None
    """not a flag: what --preset set (the fields no flag gave), filled in when the preset is applied"""


# MaMuJoCo: 4 minibatches (measured side by side: docs/results.md) and the authors' phase 2 (docs/phase2.md).
MAMUJOCO_DEFAULTS = dict(
    total_timesteps=1_000_000,
    num_steps=250,
    num_minibatches=4,
    learning_rate=3e-4,
    gae_lambda=0.93,
    update_epochs=5,
    ent_coef=0.0,
    lora_init="authors",
    lora_full_rank="narrow",
)
# Combat maps: 1 minibatch and 8 envs (measured side by side: docs/results.md, docs/history.md) and the
# authors' init with the PS learning rate in phase 2 (docs/phase2.md).
COMBAT_DEFAULTS = dict(
    total_timesteps=500_000,
    num_steps=100,
    num_minibatches=1,
    learning_rate=5e-4,
    gae_lambda=0.95,
    update_epochs=5,
    ent_coef=0.01,
    lora_init="authors",
    lora_full_rank="none",
)
ENV_DEFAULTS = {
    "ant4x2": dict(update_epochs=8),
    "humanoid9|8": dict(gae_lambda=0.9),
    "humanoid9x8": dict(gae_lambda=0.9),
    "3s5z_vs_3s6z": dict(gae_lambda=0.9),
}
# The paper's MAPPO switch points (env steps) out of its 12e6-step budget.
PAPER_SWITCH = {
    "halfcheetah2x3": 1e5,
    "walker3x2": 2e6,
    "ant4x2": 4e6,
    "humanoid9|8": 1e6,
    "humanoid9x8": 1e6,
    "3s5z": 2e5,
    "1c3s5z": 5e5,
    "3s5z_vs_3s6z": 4e6,
    "MMM2": 7e6,
}
PAPER_BUDGET, MIN_SWITCH_FRACTION = 12e6, 0.3


def default_switch_step(env: str, total_timesteps: int) -> int:
    """The paper's switch point as a fraction of its budget, times `total_timesteps`, but at least 30%."""
    return int(max(PAPER_SWITCH.get(env, 0.0) / PAPER_BUDGET, MIN_SWITCH_FRACTION) * total_timesteps)


def resolve_args(args: Args, discrete: bool) -> Args:
    """Fill the per-env defaults (None fields) and check every flag, one clear error each."""
    defaults = {**(COMBAT_DEFAULTS if discrete else MAMUJOCO_DEFAULTS), **ENV_DEFAULTS.get(args.env, {})}
    args = replace(args, **{k: v for k, v in defaults.items() if getattr(args, k) is None})
    if args.switch_step is None:
        args = replace(args, switch_step=default_switch_step(args.env, args.total_timesteps))
    if args.lora_alpha is None:
        args = replace(args, lora_alpha=float(max(args.rank, 1)))
    if args.lora_learning_rate is None:
        args = replace(args, lora_learning_rate=args.learning_rate)
    phase2 = dict(lora_critic_learning_rate=args.learning_rate, lora_clip_coef=args.clip_coef,
                  lora_ent_coef=args.ent_coef, lora_update_epochs=args.update_epochs)  # [9] phase 1's by default
    args = replace(args, **{k: v for k, v in phase2.items() if getattr(args, k) is None})
    checks = [
        (args.rank >= 0, f"--rank must be >= 0, got {args.rank}"),
        (0 < args.clip_coef < 1, f"--clip-coef must lie in (0, 1), got {args.clip_coef}"),
        (args.lora_alpha > 0, f"--lora-alpha must be > 0, got {args.lora_alpha}"),
        (args.total_timesteps > 0, f"--total-timesteps must be > 0, got {args.total_timesteps}"),
        (args.num_envs > 0, f"--num-envs must be > 0, got {args.num_envs}"),
        (args.hidden_size > 0, f"--hidden-size must be > 0, got {args.hidden_size}"),
        (args.save_interval > 0, f"--save-interval must be > 0, got {args.save_interval}"),
        (args.eval_interval >= 0, f"--eval-interval must be >= 0, got {args.eval_interval}"),
        (args.eval_episodes > 0, f"--eval-episodes must be > 0, got {args.eval_episodes}"),
        (
            (args.value_clip == "clip-coef" or args.value_clip > 0) and args.huber_delta > 0 and args.max_grad_norm > 0,
            "--value-clip, --huber-delta and --max-grad-norm must be > 0",
        ),
        (0 < args.lora_clip_coef < 1, f"--lora-clip-coef must lie in (0, 1), got {args.lora_clip_coef}"),
        (args.lora_update_epochs > 0, f"--lora-update-epochs must be > 0, got {args.lora_update_epochs}"),
        (
            args.chunk_len > 0 and args.num_steps % args.chunk_len == 0,
            f"--num-steps ({args.num_steps}) must be a positive multiple of --chunk-len ({args.chunk_len})",
        ),
        (
            0 < args.num_minibatches <= args.num_steps // args.chunk_len * args.num_envs,
            f"--num-minibatches must be in [1, number of chunks], got {args.num_minibatches}",
        ),
        (args.update_epochs > 0, f"--update-epochs must be > 0, got {args.update_epochs}"),
        (
            args.learning_rate > 0 and args.lora_learning_rate > 0 and args.lora_critic_learning_rate > 0,
            "--learning-rate, --lora-learning-rate and --lora-critic-learning-rate must be > 0",
        ),
        (0 <= args.gamma <= 1 and 0 <= args.gae_lambda <= 1, "--gamma and --gae-lambda must lie in [0, 1]"),
        (
            args.rank == 0 or args.pretrained or args.switch_step == "auto"  # --pretrained: phase 2 at once
            or 0 <= args.switch_step < args.total_timesteps,
            f"--switch-step ({args.switch_step}) must lie in [0, --total-timesteps ({args.total_timesteps}))",
        ),
        (
            args.rank == 0 or args.switch_step != "auto" or args.eval_interval > 0,
            "--switch-step auto decides on the evals: it needs --eval-interval > 0",
        ),
        (args.alternate >= 0, f"--alternate must be >= 0, got {args.alternate}"),
        (
            args.rank > 0 or not (args.alternate or args.lora_bias or args.lora_critic != "none"
                                  or args.lora_target_rank),
            "--alternate, --lora-bias, --lora-critic and --lora-target-rank act in phase 2: they need --rank > 0",
        ),
        (
            0 <= args.lora_target_rank <= args.rank and args.lora_orth_coef >= 0,
            f"--lora-target-rank must lie in [0, --rank ({args.rank})], got {args.lora_target_rank}, and "
            f"--lora-orth-coef must be >= 0, got {args.lora_orth_coef}",
        ),
        (
            not args.lora_target_rank or args.rank < args.hidden_size,
            f"--lora-target-rank needs --rank ({args.rank}) < --hidden-size ({args.hidden_size}), so that a layer "
            "can take the SVD form",
        ),
        (args.pretrained is not None or args.pretrained_critic == "transfer", "--pretrained-critic needs --pretrained"),
        (args.critic == "mlp" or args.lora_critic == "none",
         "--lora-critic adapts the MLP critic: not with --critic recurrent"),
        (args.ratio == "joint" or not discrete, "--ratio per-dim needs continuous actions"),
        (
            not set(args.lora_layers) - set(ACTOR_LAYERS),
            f"--lora-layers: unknown {sorted(set(args.lora_layers) - set(ACTOR_LAYERS))}; "
            f"choose from {', '.join(ACTOR_LAYERS)}",
        ),
        (args.device == "cpu" or torch.cuda.is_available(), "--device cuda: no CUDA device is available"),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)
    return args


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


# ---- Losses [8], per sample; the update masks them to alive agents [6] ---------------------------
def clipped_surrogate(ratio: torch.Tensor, advantages: torch.Tensor, clip: float) -> torch.Tensor:
    """PPO's min(r A, clip(r, 1 - clip, 1 + clip) A), one ratio per agent over its joint action."""
    return torch.min(ratio * advantages, ratio.clamp(1 - clip, 1 + clip) * advantages)


def per_dim_surrogate(dims_ratio: torch.Tensor, advantages: torch.Tensor, clip: float) -> torch.Tensor:
    """`--ratio per-dim` (the authors' MuJoCo MAPPO): one clipped term per action dim `(..., A)`, summed."""
    return clipped_surrogate(dims_ratio, advantages.unsqueeze(-1), clip).sum(-1)


def clipped_value_loss(
    values: torch.Tensor, old_values: torch.Tensor, target: torch.Tensor, clip: float, huber_delta: float
) -> torch.Tensor:
    """max(huber(R - v), huber(R - v_clipped)), v_clipped = v_old + clip(v - v_old, -clip, clip), on
    normalised values and returns [2]."""
    clipped = old_values + (values - old_values).clamp(-clip, clip)
    return torch.max(
        F.huber_loss(values, target, reduction="none", delta=huber_delta),
        F.huber_loss(clipped, target, reduction="none", delta=huber_delta),
    )


def gradient_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, params, max_grad_norm: float) -> None:
    optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
    optimizer.step()


def main(args: Args) -> Path:
    if args.eval_only:
        return eval_only(args, Args)  # [10]
    # [11] runs saved before the phase-2 options existed ran the loralib init and rank-r products
    args, resumed = resumed_flags(args, Args, older_defaults={"lora_init": "peft", "lora_full_rank": "none"})
    if args.env is None:
        args = replace(args, env=DEFAULT_ENV)
    args = apply_preset(args, ALGO)  # --preset: the paper's tables; fields you set win (sb3_lorasa/presets.py)
    eval_env, spec, options = open_env(args.env, args.max_allies, args.max_enemies)
    args = resolve_args(args, spec.discrete)
    if args.preset:
        print(describe(args, ALGO), flush=True)
    check_id_width(args.agent_id_width, spec.n_agents)
    device = seed_everything(args)
    metadata = run_metadata(asdict(args), device)  # [11] provenance
    E, N, T = args.num_envs, spec.n_agents, args.num_steps

    # ---- Actor [1], critic and value normaliser [2] ---------------------------------------------
    pretrained = load_checkpoint(args.pretrained)[0] if args.pretrained and not resumed else None
    clusters = find_clusters(args, resumed.backbone if resumed else pretrained)  # [12]
    actor = make_actor(spec, args, device, clusters)
    recurrent_critic = args.critic == "recurrent"  # [2]
    critic = (RecurrentCritic(spec.state_dim, N, args.hidden_size, args.agent_id_width, args.layer_norm)
              if recurrent_critic else Critic(spec.state_dim, N, args.hidden_size, args.agent_id_width)).to(device)
    value_norm = ValueNormalizer()
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, eps=1e-5)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, eps=1e-5)
    phase, global_step, iteration = 1, 0, 0
    switch_iteration = None  # the iteration phase 2 started at
    evals: list[tuple[int, float]] = []  # phase-1 (step, metric), for --switch-step auto
    arch = architecture(spec, args, clusters)  # what a checkpoint loaded into this run must match

    def start_lora_phase(probe_obs: torch.Tensor, probe_hidden: torch.Tensor) -> float:
        """[9] Freeze the backbone, add per-agent adapters, optimise only them (with the options of
        [17]). Returns the max change of the actor's output on a probe batch (0 up to float rounding)."""
        nonlocal actor_optimizer, phase, switch_iteration
        starts = torch.zeros(1, probe_obs.shape[0], device=device)
        with torch.no_grad():
            before = actor(probe_obs[None], probe_hidden, starts)
            full_rank = full_rank_layers(actor, args.rank, args.lora_full_rank, args.lora_layers)
            add_lora(actor, args.rank, args.lora_alpha, args.lora_layers, args.lora_init, full_rank, args.lora_bias,
                     svd=args.lora_target_rank > 0)
            after = actor(probe_obs[None], probe_hidden, starts)
        actor_optimizer = phase2_actor_optimizer(actor, actor_optimizer, args)
        for group in critic_optimizer.param_groups:  # the critic carries on, at phase 2's rate
            group["lr"] = args.lora_critic_learning_rate
        add_critic_lora(critic, critic_optimizer, args)
        phase, switch_iteration = 2, iteration
        return max(float((a - b).abs().max()) for a, b in zip(after, before, strict=True) if a is not None)

    if pretrained is not None:  # [9] phase 2 from it (--rank > 0), or all of it fine-tuned (--rank 0)
        what = f"--pretrained {args.pretrained}"
        load_pretrained(pretrained, arch, what, actor, critic, value_norm, critic_optimizer, args.pretrained_critic)
        warn_version_changes(pretrained.get("metadata"), metadata, what)

    # ---- Run folder, logger and envs, restored exactly on --resume [11] -----------------------------
    if resumed:
        actor_optimizer, phase, global_step, iteration, evals, switch_iteration = restore_training_state(
            resumed, args, arch, metadata, actor, critic, value_norm, actor_optimizer, critic_optimizer
        )
    run_dir, logger = open_run(args, ALGO, metadata, resumed_at=global_step if resumed else None)
    vec_env, next_obs, next_starts, hidden, recent_returns, recent_wins = start_envs(
        args, options, resumed.env_state if resumed else None, actor, device, iteration
    )
    critic_hidden = critic_start_state(critic, resumed.env_state if resumed else None, E, device)  # [2]

    def save(step: int) -> Path:
        envs_now = (vec_env, next_obs, next_starts, hidden, recent_returns, recent_wins)
        return save_training_state(
            run_dir, step, algo=ALGO, args=args, metadata=metadata, arch=arch, actor=actor, critic=critic,
            value_norm=value_norm, actor_optimizer=actor_optimizer, critic_optimizer=critic_optimizer,
            phase=phase, iteration=iteration, evals=evals, envs_now=envs_now, switch_iteration=switch_iteration,
            critic_hidden=critic_hidden,
        )

    if args.pretrained and phase == 1 and args.rank > 0:
        diff = start_lora_phase(torch.as_tensor(next_obs["obs"], device=device), hidden)
        logger.record("lora/switch_max_output_diff", diff)

    buffer = MultiAgentRolloutBuffer(
        T, E, N, spec.obs_dim, spec.state_dim, spec.agent_action_space(), args.hidden_size, args.gamma, args.gae_lambda
    )
    progress = start_progress(args, global_step, run_dir, N)
    next_eval = (global_step // args.eval_interval + 1) * args.eval_interval if args.eval_interval else None

    with GracefulInterrupt(run_dir, f"algos/{ALGO}_lora.py") as interrupt:  # an error ends with a resume hint
        while global_step < args.total_timesteps and not interrupt.requested:
            iteration_start = time.perf_counter()
            if phase == 1 and args.rank > 0 and switch_due(args.switch_step, global_step, evals, args.total_timesteps):
                diff = start_lora_phase(torch.as_tensor(next_obs["obs"], device=device), hidden)
                logger.record("lora/switch_max_output_diff", diff)
                tqdm.write(
                    f"step {global_step}: switched to LoRA fine-tuning (rank {args.rank}); "
                    f"max policy output change {diff:.2e}"
                )
            if phase == 2 and args.alternate:  # [17] blocks of --alternate iterations: adapters, backbone, ...
                logger.record("lora/trains_backbone", int(alternate_block(actor, iteration - switch_iteration,
                                                                          args.alternate)))

            # ---- Rollout [4] ----------------------------------------------------------------------------
            buffer.reset()
            finished_returns, finished_wins = [], []
            step_values = []  # a recurrent critic's normalised values, step by step [2]
            for _ in range(T):
                obs = torch.as_tensor(next_obs["obs"], device=device)
                masks = next_obs.get("action_mask")
                starts = torch.tensor(next_starts[None], device=device)
                with torch.inference_mode():  # the actor forms its per-agent weights once per rollout
                    out, log_std, new_hidden = actor(obs[None], hidden, starts)
                    if recurrent_critic:
                        state = torch.as_tensor(next_obs["state"], device=device)
                        values_now, new_critic_hidden = critic(state[None], critic_hidden, starts)
                        step_values.append(values_now[0])
                    actions, log_probs = sample_actions(  # the same draws as action_distribution's objects
                        out[0],
                        None if log_std is None else log_std[0],
                        None if masks is None else torch.as_tensor(masks, device=device),
                    )
                    log_probs_dims = None
                    if args.ratio == "per-dim":
                        log_probs_dims = action_log_probs(out[0], log_std[0], None, actions, per_dim=True)
                step_obs, rewards, dones, infos = vec_env.step(to_env_actions(actions, spec, actor.squash))
                rewards = np.repeat(rewards[:, None], N, axis=1).astype(np.float32)
                for e, info in enumerate(infos):
                    if dones[e] and info.get("TimeLimit.truncated", False):  # [5] bootstrap at time limits
                        final_state = torch.as_tensor(info["terminal_observation"]["state"], device=device)
                        final_norm = final_state_value(critic, final_state,
                                                       new_critic_hidden[e:e + 1] if recurrent_critic else None)
                        final_value = value_norm.denormalize(final_norm).cpu().numpy()
                        rewards[e] += args.gamma * final_value
                    if "episode" in info:
                        finished_returns.append(float(info["episode"]["r"]))
                        if "battle_won" in info:
                            finished_wins.append(float(info["battle_won"]))
                buffer.add_step(
                    obs=next_obs["obs"], actions=actions.cpu().numpy(), rewards=rewards, episode_starts=next_starts,
                    log_probs=log_probs, log_probs_dims=log_probs_dims,
                    states=next_obs["state"], alive=next_obs["alive"], action_masks=masks, hidden=hidden,
                    critic_hidden=critic_hidden,
                )
                next_obs, next_starts, hidden = step_obs, dones.astype(np.float32), new_hidden
                if recurrent_critic:
                    critic_hidden = new_critic_hidden
                global_step += E
            recent_returns.extend(finished_returns)
            recent_wins.extend(finished_wins)

            # ---- GAE [5] --------------------------------------------------------------------------------
            # SB3's, on denormalised values: A_t = delta_t + gamma lambda (1 - s_t+1) A_t+1, delta_t = r_t +
            # gamma (1 - s_t+1) V_t+1 - V_t, with s_t+1 SB3's episode start of step t+1 (after the last step:
            # the `dones` given here, next_starts), so no return crosses an episode's end.
            values_norm, last_norm = rollout_values(  # [2] every step's values, then after the last step
                critic, buffer, step_values, torch.as_tensor(next_obs["state"], device=device), critic_hidden,
                torch.tensor(next_starts, device=device),
            )
            buffer.set_values(values_norm, value_norm.denormalize(values_norm))
            last_values = value_norm.denormalize(last_norm)
            buffer.compute_returns_and_advantage(last_values.reshape(-1), np.repeat(next_starts, N))
            rollout_s = time.perf_counter() - iteration_start

            # ---- PPO update ---------------------------------------------------------------------------
            update_start = time.perf_counter()
            value_norm.update(buffer.per_agent(buffer.returns)[buffer.alive > 0])
            advantages = buffer.per_agent(buffer.advantages)
            alive_adv = advantages[buffer.alive > 0]  # [6] normalise over alive agents only
            advantages = (advantages - alive_adv.mean()) / (alive_adv.std() + 1e-8)
            stats = {k: [] for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac")}
            agent_entropy = []  # (N,) per minibatch: a collapse of one agent's exploration shows here
            actor_params = [p for p in actor.parameters() if p.requires_grad]
            epochs, clip, ent_coef = (  # [9] phase 2 has its own (the paper's PS+LoRA tables)
                (args.lora_update_epochs, args.lora_clip_coef, args.lora_ent_coef) if phase == 2
                else (args.update_epochs, args.clip_coef, args.ent_coef)
            )
            adaptive = phase == 2 and args.lora_target_rank > 0  # [17] AdaLoRA's penalty, importance, pruning
            value_clip = clip if args.value_clip == "clip-coef" else args.value_clip
            for _ in range(epochs):
                for mb in buffer.recurrent_chunks(
                    args.chunk_len, args.num_minibatches, advantages=advantages, device=device
                ):  # [7]
                    out, log_std, _ = actor(mb.obs, mb.hidden, mb.episode_starts)
                    dist = action_distribution(out, log_std, mb.action_masks)
                    new_log_probs = dist.log_prob(flat_actions(mb.actions, spec.discrete)).reshape(mb.alive.shape)
                    entropy = dist.entropy().reshape(mb.alive.shape)
                    log_ratio = new_log_probs - mb.old_log_probs
                    ratio = log_ratio.exp()
                    if args.ratio == "per-dim":  # [8]
                        dims_log_probs = action_log_probs(out, log_std, None, mb.actions, per_dim=True)
                        surrogate = per_dim_surrogate((dims_log_probs - mb.old_log_probs_dims).exp(), mb.advantages,
                                                      clip)
                    else:
                        surrogate = clipped_surrogate(ratio, mb.advantages, clip)
                    policy_loss = -masked_mean(surrogate, mb.alive)  # [6] alive agents only
                    entropy_mean = masked_mean(entropy, mb.alive)
                    actor_loss = policy_loss - ent_coef * entropy_mean
                    if adaptive:  # [17] keeps P and Q close to orthonormal
                        actor_loss = actor_loss + args.lora_orth_coef * orthogonality_penalty(actor)
                    new_values = (critic(mb.states, mb.critic_hidden, mb.episode_starts)[0] if recurrent_critic
                                  else critic(mb.states))
                    value_loss = masked_mean(
                        clipped_value_loss(new_values, mb.old_values_norm, value_norm.normalize(mb.returns),
                                           value_clip, args.huber_delta),
                        mb.alive,
                    )
                    if not (torch.isfinite(actor_loss) and torch.isfinite(value_loss)):
                        raise NonFiniteLoss(
                            f"non-finite loss at step {global_step} (policy {float(policy_loss)}, "
                            f"value {float(value_loss)})"
                        )
                    gradient_step(actor_optimizer, actor_loss, actor_params, args.max_grad_norm)
                    if adaptive:
                        update_importance(actor)
                    gradient_step(critic_optimizer, value_loss, critic.parameters(), args.max_grad_norm)

                    with torch.no_grad():
                        stats["policy_loss"].append(float(policy_loss))
                        stats["value_loss"].append(float(value_loss))
                        stats["entropy"].append(float(entropy_mean))
                        agent_entropy.append((entropy * mb.alive).sum((0, 1)) / mb.alive.sum((0, 1)).clamp(min=1.0))
                        stats["approx_kl"].append(float(masked_mean((ratio - 1) - log_ratio, mb.alive)))
                        stats["clipfrac"].append(
                            float(masked_mean(((ratio - 1).abs() > clip).float(), mb.alive))
                        )
            iteration += 1
            if adaptive:  # [17] mask the least important singular values down to this iteration's budget
                done = phase2_progress(iteration, switch_iteration, args.total_timesteps, T * E)
                logger.record("lora/rank_budget", prune_to_budget(actor, actor_optimizer, args.lora_target_rank, done))
                logger.record("lora/orth_penalty", float(orthogonality_penalty(actor).detach()))
            update_s = time.perf_counter() - update_start

            # ---- Logs, evaluation [10], checkpoints [11] ------------------------------------------------------
            entropy_per_agent = torch.stack(agent_entropy).mean(0).tolist()
            record_iteration(logger, stats, entropy_per_agent, buffer, actor, critic, phase, global_step, iteration)
            if finished_returns:
                logger.record("charts/episodic_return", float(np.mean(finished_returns)))
            if finished_wins:
                logger.record("charts/win_rate", float(np.mean(finished_wins)))
            logger.record("charts/clip_coef", clip)
            logger.record("charts/ent_coef", ent_coef)
            logger.record("charts/SPS", int(T * E / (time.perf_counter() - iteration_start)))
            logger.record("time/rollout_s", rollout_s)
            logger.record("time/update_s", update_s)
            if next_eval is not None and global_step >= next_eval or global_step >= args.total_timesteps:
                result = evaluate(actor, eval_env, spec, args.eval_episodes, args.seed + 10_000, device)
                for key, value in result.items():
                    logger.record(f"eval/{key}", value)
                if phase == 1:
                    evals.append((global_step, switch_metric(result)))
                tqdm.write(f"step {global_step}: eval " + ", ".join(f"{k} {v:.3f}" for k, v in result.items()))
                next_eval = (global_step // args.eval_interval + 1) * args.eval_interval if args.eval_interval else None
            with writing("the run's logs", run_dir):
                logger.dump(global_step)
            show_progress(progress, T * E, iteration_start, phase, recent_returns, recent_wins)
            if iteration % args.save_interval == 0 or global_step >= args.total_timesteps or interrupt.requested:
                save(global_step)

    return close_run(run_dir, progress, vec_env, logger, interrupt.requested, global_step)


if __name__ == "__main__":
    run_cli(main, preset_cli(Args, ALGO, DEFAULT_ENV), one_line=(NonFiniteLoss,))
