"""Recurrent MAPPO with LoRASA: parameter-sharing pretraining, then per-agent low-rank adapters.

    python algos/mappo_lora.py --env walker3x2 --rank 8          # PS, then PS+LoRA after --switch-step
    python algos/mappo_lora.py --env 3m --rank 0                  # plain PS (+ agent id)
    python algos/mappo_lora.py --env 2s3z --sharing nps           # one network per agent
    python algos/mappo_lora.py --eval-only --checkpoint runs/<run>  # merged adapters, deterministic
    python algos/mappo_lora.py --env 3m --max-allies 8 --max-enemies 8 --agent-id-width 8 --rank 0   # 8m's sizes
    python algos/mappo_lora.py --env 8m --agent-id-width 8 --rank 8 --pretrained runs/<that run>  # 3m -> 8m [1]

Implementation details (the numbers mark the code below):
 [1] Actor fc1 -> fc2 -> fc3 -> GRU -> fc6 -> head, hidden 64, ReLU, input LayerNorm, orthogonal
     init with gain 0.01 on the head; every layer is an `AgentLinear`, so PS / NPS / MTL are group
     tables of the same layers (sb3_lorasa/networks.py). The actor appends a one-hot agent id,
     padded with zeros to `--agent-id-width` (0: none). A PS backbone moves to another combat map
     of the same sizes (`--max-allies` / `--max-enemies` pad the layout; sb3_lorasa/transfer.py):
     `--pretrained` of it gives each agent there a fresh adapter, `--eval-only --env` runs it zero-shot.
 [2] Centralised critic on [global state, one-hot agent id], shared by all agents, with value
     normalisation (the critic predicts normalised values; GAE uses denormalised ones).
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

Where the MaMuJoCo path still differs from the paper's code (ZBN111/ICML2025_LoRASA, its MuJoCo
configs), on purpose or untested; none of these was changed without a measurement:
 - PPO ratio: one ratio per agent from the log-prob summed over action dims (PPO, CleanRL, SB3);
   theirs clips a ratio per action dim and sums the clipped terms, which allows larger steps
   (`--ratio per-dim`, in both phases; measured in phase 2 only, docs/phase2.md).
 - Rollout: 8 envs x 250 steps = 2000 env steps per update (theirs 16 x 250; Ant 25 x 160), the
   paper's 5 epochs (Ant 8, from the paper's appendix; their configs use 5 / 3 / 3 epochs on
   HalfCheetah / Walker / Ant), and 4 minibatches per epoch where they use 1 (measured:
   docs/results.md). That is far more updates per env step than theirs, which a 1M-step budget
   needs: they train for 12M.
 - Networks: LayerNorm on the input and after the GRU only (theirs after every hidden layer); an
   MLP critic (theirs recurrent, like the actor).
 - Observations: gymnasium-robotics' defaults, whose local observations include the root's
   position and velocity (theirs omit them), on MuJoCo v5 (theirs v2 through mujoco-py).
 - Value normalisation: one running mean / variance for all agents, updated once per rollout
   (theirs one exponential average per agent, updated every minibatch); time limits bootstrap
   gamma * V(final state) (theirs zero the advantage of the truncated step).
 - Phase 2 trains all adapters with one Adam optimiser and carries the critic, its optimiser and
   the value normaliser over from phase 1 (theirs restart them in a new run). Its learning rate is
   the PS rate, as theirs (`--lora-learning-rate`).
"""

from __future__ import annotations

import random
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a file from a source checkout

import numpy as np
import torch
import torch.nn.functional as F
import tyro
from stable_baselines3.common.logger import CSVOutputFormat, HumanOutputFormat, Logger, TensorBoardOutputFormat
from stable_baselines3.common.utils import explained_variance
from tqdm import tqdm

from sb3_lorasa.buffer import MultiAgentRolloutBuffer
from sb3_lorasa.checkpoints import (
    check_compatible,
    load_backbone,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
    writing,
)
from sb3_lorasa.cli import GracefulInterrupt, run_cli
from sb3_lorasa.distributions import action_distribution, action_log_probs, flat_actions, sample_actions
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.evaluation import evaluate, write_gif
from sb3_lorasa.lora import add_lora, count_parameters, load_lora_state_dict, lora_parameters, lora_state_dict
from sb3_lorasa.networks import ACTOR_LAYERS, Critic, RecurrentActor, ValueNormalizer, full_rank_layers
from sb3_lorasa.provenance import run_metadata, warn_version_changes, write_metadata
from sb3_lorasa.switch import switch_due, switch_metric
from sb3_lorasa.transfer import check_fits, check_id_width, eval_args, load_pretrained, with_own_agent_buffers
from sb3_lorasa.vec_envs import (
    EnvSpec,
    env_options,
    env_snapshot,
    make_array_env,
    make_vec_env,
    restore_vec_env,
    to_env_actions,
)

ALGO = "mappo"
DEFAULT_ENV = "walker3x2"


@dataclass
class Args:
    # ---- Env and budget ------------------------------------------------------------------------------
    env: str | None = None
    """env name (default walker3x2; with --eval-only, the checkpoint's): a MaMuJoCo scenario (halfcheetah2x3,
    ant4x2, walker3x2, humanoid9|8), a combat map (3m, 8m, 2s3z, 3s5z, 1c3s5z, 3s5z_vs_3s6z, MMM, MMM2),
    mamujoco:<Scenario>-<conf>, or package.module:factory"""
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
    value_clip: float = 0.2
    """value clipping range (normalised values)"""
    huber_delta: float = 10.0
    """Huber loss delta of the value loss"""
    max_grad_norm: float = 10.0
    """gradient-norm clip, applied to actor and critic separately"""
    # ---- Recurrence and networks [1] [3] [7] ---------------------------------------------------------
    chunk_len: int = 10
    """length of the recurrent training chunks"""
    hidden_size: int = 64
    """width of actor and critic"""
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
            args.value_clip > 0 and args.huber_delta > 0 and args.max_grad_norm > 0,
            "--value-clip, --huber-delta and --max-grad-norm must be > 0",
        ),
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
            args.learning_rate > 0 and args.lora_learning_rate > 0,
            "--learning-rate and --lora-learning-rate must be > 0",
        ),
        (0 <= args.gamma <= 1 and 0 <= args.gae_lambda <= 1, "--gamma and --gae-lambda must lie in [0, 1]"),
        (
            args.rank == 0 or args.switch_step == "auto" or 0 <= args.switch_step < args.total_timesteps,
            f"--switch-step ({args.switch_step}) must lie in [0, --total-timesteps ({args.total_timesteps}))",
        ),
        (
            args.rank == 0 or args.switch_step != "auto" or args.eval_interval > 0,
            "--switch-step auto decides on the evals: it needs --eval-interval > 0",
        ),
        (args.pretrained is not None or args.pretrained_critic == "transfer", "--pretrained-critic needs --pretrained"),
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


def method_name(args: Args) -> str:
    return args.sharing + (f"+lora{args.rank}" if args.rank else "")


def make_actor(spec: EnvSpec, args: Args, device: torch.device, clusters: list[int] | None = None) -> RecurrentActor:
    return RecurrentActor(
        spec.obs_dim,
        spec.n_agents,
        spec.action_dim,
        spec.discrete,
        args.hidden_size,
        args.sharing,
        clusters,
        args.squash_actions,
        args.agent_id_width,
    ).to(device).compile_update(args.compile)


def architecture(spec: EnvSpec, args: Args, clusters: list[int] | None) -> dict:
    """What a checkpoint must share with this run to be loaded into it."""
    return {
        "env": args.env,
        **spec.meta(),
        "hidden_size": args.hidden_size,
        "sharing": args.sharing,
        "clusters": clusters,
        "squash_actions": args.squash_actions,
        "agent_id_width": spec.n_agents if args.agent_id_width is None else args.agent_id_width,
    }


def find_clusters(args: Args, checkpoint: dict | None) -> list[int] | None:
    """[12] SePS groups: those of the checkpoint this run continues, else clustered afresh."""
    if args.sharing != "seps":
        return None
    arch = checkpoint["arch"] if checkpoint is not None else {}
    if arch.get("clusters") is not None and arch["env"] == args.env:  # another map's clusters do not fit
        return arch["clusters"]
    from sb3_lorasa.seps import seps_clusters  # imports scikit-learn (seconds), so only for SePS runs

    try:
        return seps_clusters(args.env, seed=args.seed, k=args.seps_k)
    except ValueError as err:
        raise ConfigError(f"--sharing seps: {err}") from None


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


class NonFiniteLoss(RuntimeError):
    pass


def main(args: Args) -> Path:
    if args.eval_only:
        return eval_only(args)
    resumed = None
    if args.resume:
        resumed = load_checkpoint(args.resume, env_state=True)  # [11] the only reader of the pickled envs
        # runs saved before the phase-2 options existed ran the loralib init and rank-r products
        saved = Args(**{"lora_init": "peft", "lora_full_rank": "none", **resumed[0]["args"]})
        args = replace(
            saved,
            resume=args.resume,
            progress_bar=args.progress_bar,
            total_timesteps=args.total_timesteps or saved.total_timesteps,
        )

    if args.env is None:
        args = replace(args, env=DEFAULT_ENV)

    # ---- Environments ------------------------------------------------------------------------
    options = env_options(args.env, args.max_allies, args.max_enemies)
    try:
        probe_env = make_array_env(args.env, **options)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    spec = EnvSpec.of(probe_env)
    args = resolve_args(args, spec.discrete)
    check_id_width(args.agent_id_width, spec.n_agents)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.distributions.Distribution.set_default_validate_args(False)  # argument checks on every step are costly
    device = torch.device(args.device)
    metadata = run_metadata(asdict(args), device)  # [11] provenance
    E, N, T = args.num_envs, spec.n_agents, args.num_steps

    # ---- Actor [1], critic and value normaliser [2] ---------------------------------------------
    pretrained = load_checkpoint(args.pretrained)[0] if args.pretrained and not resumed else None
    clusters = find_clusters(args, resumed[0] if resumed else pretrained)
    if clusters is not None:
        print(f"SePS clusters (group of each agent): {clusters}", file=sys.stderr)
    actor = make_actor(spec, args, device, clusters)
    critic = Critic(spec.state_dim, N, args.hidden_size, args.agent_id_width).to(device)
    value_norm = ValueNormalizer()
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, eps=1e-5)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, eps=1e-5)
    phase, global_step, iteration = 1, 0, 0
    evals: list[tuple[int, float]] = []  # phase-1 (step, metric), for --switch-step auto

    def start_lora_phase(probe_obs: torch.Tensor, probe_hidden: torch.Tensor) -> float:
        """[9] Freeze the backbone, add per-agent adapters, optimise only them. Returns the max
        change of the actor's output on a probe batch (0 up to float rounding)."""
        nonlocal actor_optimizer, phase
        starts = torch.zeros(1, probe_obs.shape[0], device=device)
        with torch.no_grad():
            before = actor(probe_obs[None], probe_hidden, starts)
            full_rank = full_rank_layers(actor, args.rank, args.lora_full_rank, args.lora_layers)
            add_lora(actor, args.rank, args.lora_alpha, args.lora_layers, args.lora_init, full_rank)
            after = actor(probe_obs[None], probe_hidden, starts)
        actor_optimizer = torch.optim.Adam(lora_parameters(actor), lr=args.lora_learning_rate, eps=1e-5)
        phase = 2
        return max(float((a - b).abs().max()) for a, b in zip(after, before, strict=True) if a is not None)

    if pretrained is not None:  # [9] phase 2 from it (--rank > 0), or all of it fine-tuned (--rank 0)
        what = f"--pretrained {args.pretrained}"
        load_pretrained(
            pretrained, architecture(spec, args, clusters), what, actor, critic, value_norm, critic_optimizer,
            args.pretrained_critic,
        )
        warn_version_changes(pretrained.get("metadata"), metadata, what)

    # ---- Run folder, logger ----------------------------------------------------------------------
    if resumed:
        run_dir = Path(args.resume)
        backbone, adapters, env_state = resumed
        check_compatible(backbone["arch"], architecture(spec, args, clusters), f"--resume {args.resume}")
        warn_version_changes(backbone.get("metadata"), metadata, f"--resume {args.resume}")
        if adapters:
            load_lora_state_dict(actor, adapters)  # adds the adapters and freezes the backbone
            actor_optimizer = torch.optim.Adam(lora_parameters(actor), lr=args.lora_learning_rate, eps=1e-5)
        load_backbone(actor, backbone["actor"], f"--resume {args.resume}")
        critic.load_state_dict(backbone["critic"])
        value_norm.load_state_dict(backbone["value_norm"])
        actor_optimizer.load_state_dict(backbone["actor_optimizer"])
        critic_optimizer.load_state_dict(backbone["critic_optimizer"])
        phase, global_step, iteration = backbone["phase"], backbone["global_step"], backbone["iteration"]
        evals = [tuple(e) for e in backbone.get("evals", [])]
        set_rng_state(backbone["rng"])
    else:
        run_name = args.run_name or f"{args.env}__{ALGO}__{method_name(args)}__{args.seed}__{int(time.time())}"
        run_dir = Path(args.runs_dir) / run_name
        if (run_dir / "checkpoints").exists():
            raise ConfigError(f"run folder {str(run_dir)!r} already has checkpoints: use --resume {run_dir}")
        with writing("the run folder", run_dir.parent):
            run_dir.mkdir(parents=True, exist_ok=True)
        env_state = None
    write_metadata(run_dir, metadata, global_step if resumed else None)
    # A resumed run writes a new CSV file: SB3's CSV writer truncates the file it opens.
    csv_name = f"progress_resumed_at_{global_step}.csv" if resumed else "progress.csv"
    with writing("the run's logs", run_dir):
        formats = [CSVOutputFormat(str(run_dir / csv_name)), TensorBoardOutputFormat(str(run_dir))]
    if not args.progress_bar:
        formats.append(HumanOutputFormat(sys.stdout))
    logger = Logger(str(run_dir), formats)
    if args.track:
        try:
            import wandb
        except ImportError:
            raise ConfigError("--track needs Weights & Biases: pip install wandb") from None
        wandb.init(project=args.wandb_project_name, name=run_dir.name, config=asdict(args), sync_tensorboard=True)

    # ---- Vectorised envs (restored exactly on resume) ---------------------------------------------
    if env_state is not None:  # saved for every vec env but subproc, unless the envs pickle afresh
        vec_env = restore_vec_env(env_state["envs"], args.seed)
        next_obs, next_starts = env_state["next_obs"], env_state["next_starts"]
        hidden = torch.as_tensor(env_state["hidden"], device=device)
        recent_returns, recent_wins = env_state["recent_returns"], env_state["recent_wins"]
    else:
        vec_env = make_vec_env(args.env, E, args.seed + 1000 * iteration, args.vec_env, options=options)
        next_obs, next_starts = vec_env.reset(), np.ones(E, np.float32)
        hidden = actor.initial_state(E, device)
        recent_returns, recent_wins = deque(maxlen=20), deque(maxlen=20)
    eval_env = probe_env

    if args.pretrained and phase == 1 and args.rank > 0:
        diff = start_lora_phase(torch.as_tensor(next_obs["obs"], device=device), hidden)
        logger.record("lora/switch_max_output_diff", diff)

    buffer = MultiAgentRolloutBuffer(
        T, E, N, spec.obs_dim, spec.state_dim, spec.agent_action_space(), args.hidden_size, args.gamma, args.gae_lambda
    )

    def save(final_step: int) -> Path:
        backbone = {
            "algo": ALGO,
            "args": asdict(args),
            "metadata": metadata,
            "arch": architecture(spec, args, clusters),
            "actor": {k: v for k, v in actor.state_dict().items() if ".lora_" not in k},
            "critic": critic.state_dict(),
            "value_norm": value_norm.state_dict(),
            "actor_optimizer": actor_optimizer.state_dict(),
            "critic_optimizer": critic_optimizer.state_dict(),
            "phase": phase,
            "global_step": final_step,
            "iteration": iteration,
            "evals": evals,
            "rng": rng_state(),
            "lora": {
                "rank": args.rank,
                "alpha": args.lora_alpha,
                "layers": list(args.lora_layers),
                "init": args.lora_init,
                "full_rank": args.lora_full_rank,
            },
        }
        envs_now = None
        if (snapshot := env_snapshot(vec_env)) is not None:
            envs_now = {
                "envs": snapshot,
                "next_obs": next_obs,
                "next_starts": next_starts,
                "hidden": hidden.cpu().numpy(),
                "recent_returns": recent_returns,
                "recent_wins": recent_wins,
            }
        return save_checkpoint(run_dir, final_step, backbone, lora_state_dict(actor) if phase == 2 else None, envs_now)

    progress = tqdm(
        total=args.total_timesteps, initial=global_step, unit="step", disable=not args.progress_bar, dynamic_ncols=True
    )
    next_eval = (global_step // args.eval_interval + 1) * args.eval_interval if args.eval_interval else None
    print(
        f"run: {run_dir}  env: {args.env} ({N} agents)  method: {method_name(args)}  "
        f"switch at: {args.switch_step if args.rank else '-'}",
        file=sys.stderr,
    )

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

            # ---- Rollout [4] ----------------------------------------------------------------------------
            buffer.reset()
            finished_returns, finished_wins = [], []
            for _ in range(T):
                obs = torch.as_tensor(next_obs["obs"], device=device)
                state = torch.as_tensor(next_obs["state"], device=device)
                masks = next_obs.get("action_mask")
                with torch.inference_mode():  # the actor forms its per-agent weights once per rollout
                    out, log_std, new_hidden = actor(obs[None], hidden, torch.tensor(next_starts[None], device=device))
                    actions, log_probs = sample_actions(  # the same draws as action_distribution's objects
                        out[0],
                        None if log_std is None else log_std[0],
                        None if masks is None else torch.as_tensor(masks, device=device),
                    )
                    values_norm = critic(state)
                    values = value_norm.denormalize(values_norm)
                    log_probs_dims = None
                    if args.ratio == "per-dim":
                        log_probs_dims = action_log_probs(out[0], log_std[0], None, actions, per_dim=True)
                step_obs, rewards, dones, infos = vec_env.step(to_env_actions(actions, spec, actor.squash))
                rewards = np.repeat(rewards[:, None], N, axis=1).astype(np.float32)
                for e, info in enumerate(infos):
                    if dones[e] and info.get("TimeLimit.truncated", False):  # [5] bootstrap at time limits
                        final_state = torch.as_tensor(info["terminal_observation"]["state"], device=device)
                        with torch.no_grad():
                            final_value = value_norm.denormalize(critic(final_state)).cpu().numpy()
                        rewards[e] += args.gamma * final_value
                    if "episode" in info:
                        finished_returns.append(float(info["episode"]["r"]))
                        if "battle_won" in info:
                            finished_wins.append(float(info["battle_won"]))
                buffer.add_step(
                    next_obs["obs"],
                    actions.cpu().numpy(),
                    rewards,
                    next_starts,
                    values,
                    values_norm,
                    log_probs,
                    next_obs["state"],
                    next_obs["alive"],
                    masks,
                    hidden,
                    log_probs_dims,
                )
                next_obs, next_starts, hidden = step_obs, dones.astype(np.float32), new_hidden
                global_step += E
            recent_returns.extend(finished_returns)
            recent_wins.extend(finished_wins)

            with torch.no_grad():  # [5] GAE by SB3, on denormalised values
                last_values = value_norm.denormalize(critic(torch.as_tensor(next_obs["state"], device=device)))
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
            for _ in range(args.update_epochs):
                for mb in buffer.recurrent_chunks(
                    args.chunk_len, args.num_minibatches, advantages=advantages, device=device
                ):  # [7]
                    out, log_std, _ = actor(mb.obs, mb.hidden, mb.episode_starts)
                    dist = action_distribution(out, log_std, mb.action_masks)
                    new_log_probs = dist.log_prob(flat_actions(mb.actions, spec.discrete)).reshape(mb.alive.shape)
                    entropy = dist.entropy().reshape(mb.alive.shape)
                    log_ratio = new_log_probs - mb.old_log_probs
                    ratio = log_ratio.exp()
                    # [8] clipped surrogate, masked to alive agents [6]
                    if args.ratio == "per-dim":  # one clipped ratio per action dim, the terms summed
                        dims_ratio = (
                            action_log_probs(out, log_std, None, mb.actions, per_dim=True) - mb.old_log_probs_dims
                        ).exp()
                        adv = mb.advantages.unsqueeze(-1)
                        surrogate = torch.min(
                            dims_ratio * adv, dims_ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef) * adv
                        ).sum(-1)
                    else:
                        surrogate = torch.min(
                            ratio * mb.advantages, ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef) * mb.advantages
                        )
                    policy_loss = -masked_mean(surrogate, mb.alive)
                    entropy_mean = masked_mean(entropy, mb.alive)
                    actor_loss = policy_loss - args.ent_coef * entropy_mean

                    new_values = critic(mb.states)
                    target = value_norm.normalize(mb.returns)
                    clipped = mb.old_values_norm + (new_values - mb.old_values_norm).clamp(
                        -args.value_clip, args.value_clip
                    )
                    value_loss = masked_mean(
                        torch.max(
                            F.huber_loss(new_values, target, reduction="none", delta=args.huber_delta),
                            F.huber_loss(clipped, target, reduction="none", delta=args.huber_delta),
                        ),
                        mb.alive,
                    )
                    if not (torch.isfinite(actor_loss) and torch.isfinite(value_loss)):
                        raise NonFiniteLoss(
                            f"non-finite loss at step {global_step} (policy {float(policy_loss)}, "
                            f"value {float(value_loss)})"
                        )

                    actor_optimizer.zero_grad()
                    actor_loss.backward()
                    torch.nn.utils.clip_grad_norm_(actor_params, args.max_grad_norm)
                    actor_optimizer.step()
                    critic_optimizer.zero_grad()
                    value_loss.backward()
                    torch.nn.utils.clip_grad_norm_(critic.parameters(), args.max_grad_norm)
                    critic_optimizer.step()

                    with torch.no_grad():
                        stats["policy_loss"].append(float(policy_loss))
                        stats["value_loss"].append(float(value_loss))
                        stats["entropy"].append(float(entropy_mean))
                        agent_entropy.append((entropy * mb.alive).sum((0, 1)) / mb.alive.sum((0, 1)).clamp(min=1.0))
                        stats["approx_kl"].append(float(masked_mean((ratio - 1) - log_ratio, mb.alive)))
                        stats["clipfrac"].append(
                            float(masked_mean(((ratio - 1).abs() > args.clip_coef).float(), mb.alive))
                        )
            update_s = time.perf_counter() - update_start
            iteration += 1

            # ---- Logging, evaluation [10], checkpoints [11] --------------------------------------------------
            alive_rows = buffer.alive.reshape(T, E * N) > 0  # dead agents are left out, as in the losses
            for key, history in stats.items():
                logger.record(f"losses/{key}", float(np.mean(history)))
            for i, value in enumerate(torch.stack(agent_entropy).mean(0).tolist()):
                logger.record(f"policy/entropy_agent{i}", value)
            for key, value in actor.diagnostics().items():  # std per agent, adapter norms per layer
                logger.record(key, value)
            logger.record(
                "losses/explained_variance",
                float(explained_variance(buffer.values[alive_rows], buffer.returns[alive_rows])),
            )
            if finished_returns:
                logger.record("charts/episodic_return", float(np.mean(finished_returns)))
            if finished_wins:
                logger.record("charts/win_rate", float(np.mean(finished_wins)))
            logger.record("charts/SPS", int(T * E / (time.perf_counter() - iteration_start)))
            logger.record("time/rollout_s", rollout_s)
            logger.record("time/update_s", update_s)
            logger.record("params/actor_trainable", count_parameters(actor, trainable_only=True))
            logger.record("params/trainable", count_parameters(actor, True) + count_parameters(critic, True))
            logger.record("params/total", count_parameters(actor) + count_parameters(critic))
            logger.record("phase", phase)
            logger.record("time/total_timesteps", global_step)
            logger.record("time/iterations", iteration)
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
            progress.update(T * E)
            postfix = {"SPS": int(T * E / (time.perf_counter() - iteration_start)), "phase": phase}
            if recent_returns:
                postfix["return"] = f"{np.mean(recent_returns):.2f}"
            if recent_wins:
                postfix["win"] = f"{np.mean(recent_wins):.2f}"
            progress.set_postfix(postfix)
            if iteration % args.save_interval == 0 or global_step >= args.total_timesteps or interrupt.requested:
                save(global_step)

    progress.close()
    vec_env.close()
    logger.close()
    status = "interrupted" if interrupt.requested else "done"
    print(f"{status}: {global_step} steps; checkpoint in {run_dir / 'checkpoints'}", file=sys.stderr)
    return run_dir


def eval_only(args: Args) -> Path:
    """[10] Load a checkpoint, merge the adapters and evaluate deterministically."""
    if not args.checkpoint:
        raise ConfigError("--eval-only needs --checkpoint RUN_DIR_OR_FOLDER")
    backbone, adapters, _ = load_checkpoint(args.checkpoint)
    saved = eval_args(args, Args(**backbone["args"]))  # on --env, if given: zero-shot on another map
    what = f"--checkpoint {args.checkpoint}"
    render_mode = "rgb_array" if args.capture_gif else None
    options = env_options(saved.env, saved.max_allies, saved.max_enemies)
    try:
        env = make_array_env(saved.env, render_mode=render_mode, **options)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    spec = EnvSpec.of(env)
    clusters = backbone["arch"].get("clusters")
    check_fits(backbone["arch"], architecture(spec, saved, clusters), what)
    actor = make_actor(spec, saved, torch.device(args.device), clusters)
    if adapters:
        if saved.env != backbone["arch"]["env"]:
            raise ConfigError(f"{what}: its adapters belong to the agents of {backbone['arch']['env']}; "
                              f"evaluate a PS (phase-1) checkpoint on {saved.env}")
        load_lora_state_dict(actor, adapters)
    load_backbone(actor, with_own_agent_buffers(backbone["actor"], actor), what)
    frames: list | None = [] if args.capture_gif else None
    result = evaluate(
        actor, env, spec, 1 if args.capture_gif else args.eval_episodes, args.seed + 10_000, args.device, frames
    )
    print(
        f"eval ({saved.env}, {method_name(saved)}, step {backbone['global_step']}): "
        + ", ".join(f"{k} {v:.3f}" for k, v in result.items())
    )
    if frames:
        path = write_gif(frames, Path(args.checkpoint) / f"eval_{backbone['global_step']}.gif")
        print(f"wrote {path}")
    return Path(args.checkpoint)


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args), one_line=(NonFiniteLoss,))
