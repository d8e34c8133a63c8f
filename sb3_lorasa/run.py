"""A training run's plumbing, the same for both scripts (algos/mappo_lora.py, algos/a2po_lora.py).

What a reader of a script does not need inline to follow the algorithm, one call each where the
script needs it: the flags of a resumed run (`resumed_flags`), the env a run probes for its sizes
(`open_env`), seeding (`seed_everything`), the actor a run's flags describe and the record a
checkpoint of it must match (`make_actor`, `architecture`, `find_clusters`), the run folder with
its metadata and loggers (`open_run`), the envs, made or restored exactly (`start_envs`), the whole
training state saved and read back (`save_training_state`, `restore_training_state`), an
iteration's diagnostics (`record_iteration`), the progress bar and the end of a run
(`start_progress`, `show_progress`, `close_run`), and `--eval-only` (`eval_only`).

The algorithm itself (rollout, GAE, the update, the LoRA switch, the evals that decide it) stays in
the scripts. The order of everything that draws from or sets the global RNGs is the scripts' (seed,
actor and critic init, their states restored, the envs), so a fixed seed gives the same run.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from stable_baselines3.common.logger import CSVOutputFormat, HumanOutputFormat, Logger, TensorBoardOutputFormat
from stable_baselines3.common.utils import explained_variance, set_random_seed
from stable_baselines3.common.vec_env import VecEnv
from tqdm import tqdm

import envs
from sb3_lorasa.beyond import (
    add_critic_lora,
    check_options,
    check_resumed_options,
    options_record,
    phase2_actor_optimizer,
)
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
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.evaluation import evaluate, write_gif
from sb3_lorasa.lora import count_parameters, load_lora_state_dict, lora_state_dict
from sb3_lorasa.networks import RecurrentActor, RecurrentCritic, ValueNormalizer
from sb3_lorasa.provenance import warn_version_changes, write_metadata
from sb3_lorasa.transfer import check_fits, eval_args, with_own_agent_buffers
from sb3_lorasa.vec_envs import EnvSpec, env_options, env_snapshot, make_array_env, make_vec_env, restore_vec_env


class Checkpoint(NamedTuple):
    """A checkpoint as `load_checkpoint` reads it; `env_state` only for `--resume`."""

    backbone: dict
    adapters: dict | None
    env_state: Any | None


# ---- Before training: flags, env, seeds, networks --------------------------------------------------------


def resumed_flags(args: Any, args_type: type, older_defaults: dict | None = None) -> tuple[Any, Checkpoint | None]:
    """With `--resume RUN`: the run's saved flags (from the command line only `--total-timesteps`, to
    extend it, and `--progress-bar`) and its checkpoint, the pickled envs included (the only reader of
    them); `older_defaults` fill flags that runs of older versions did not save. Else `(args, None)`."""
    if not args.resume:
        return args, None
    resumed = Checkpoint(*load_checkpoint(args.resume, env_state=True))
    saved = args_type(**{**(older_defaults or {}), **resumed.backbone["args"]})
    check_resumed_options(args, saved, f"--resume {args.resume}")
    args = replace(
        saved,
        resume=args.resume,
        progress_bar=args.progress_bar,
        total_timesteps=args.total_timesteps or saved.total_timesteps,
    )
    return args, resumed


def open_env(
    env_id: str, max_allies: int | None, max_enemies: int | None, render_mode: str | None = None
) -> tuple[envs.ArrayEnv, EnvSpec, dict]:
    """`(env, its spec, env options)`: one `ArrayEnv` of `--env` with `--max-allies` / `--max-enemies`;
    an env that cannot be made ends in one `ConfigError` line."""
    options = env_options(env_id, max_allies, max_enemies)
    try:
        env = make_array_env(env_id, render_mode=render_mode, **options)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return env, EnvSpec.of(env), options


def seed_everything(args: Any) -> torch.device:
    """Seed python, numpy and torch with `--seed`, set torch's threads and determinism; the run's device."""
    set_random_seed(args.seed)
    torch.set_num_threads(args.threads)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.distributions.Distribution.set_default_validate_args(False)  # argument checks on every step are costly
    return torch.device(args.device)


def method_name(args: Any) -> str:
    return args.sharing + (f"+lora{args.rank}" if args.rank else "")


def make_actor(
    spec: EnvSpec, args: Any, device: torch.device | str, clusters: list[int] | None = None
) -> RecurrentActor:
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
        args.layer_norm,
    ).to(device).compile_update(args.compile)


def architecture(spec: EnvSpec, args: Any, clusters: list[int] | None) -> dict:
    """What a checkpoint must share with this run to be loaded into it."""
    return {
        "env": args.env,
        **spec.meta(),
        "hidden_size": args.hidden_size,
        "sharing": args.sharing,
        "clusters": clusters,
        "squash_actions": args.squash_actions,
        "agent_id_width": spec.n_agents if args.agent_id_width is None else args.agent_id_width,
        "layer_norm": args.layer_norm,
        "critic": args.critic,
    }


def find_clusters(args: Any, checkpoint: dict | None) -> list[int] | None:
    """SePS groups: those of the checkpoint this run continues, else clustered afresh (and printed)."""
    if args.sharing != "seps":
        return None
    arch = checkpoint["arch"] if checkpoint is not None else {}
    if arch.get("clusters") is not None and arch["env"] == args.env:  # another map's clusters do not fit
        clusters = arch["clusters"]
    else:
        from sb3_lorasa.seps import seps_clusters  # imports scikit-learn (seconds), so only for SePS runs

        try:
            clusters = seps_clusters(args.env, seed=args.seed, k=args.seps_k)
        except ValueError as err:
            raise ConfigError(f"--sharing seps: {err}") from None
    print(f"SePS clusters (group of each agent): {clusters}", file=sys.stderr)
    return clusters


# ---- The run folder and its envs -------------------------------------------------------------------------


def open_run(args: Any, algo: str, metadata: dict, resumed_at: int | None) -> tuple[Path, Logger]:
    """`(run folder, logger)`: a new folder under `--runs-dir` (or the `--resume` one, `resumed_at`
    its step), its metadata.json, SB3's logger (CSV, TensorBoard, and stdout without a progress bar)
    and W&B with `--track`. A resumed run writes new metadata and CSV files beside the old ones."""
    if resumed_at is not None:
        run_dir = Path(args.resume)
    else:
        run_name = args.run_name or f"{args.env}__{algo}__{method_name(args)}__{args.seed}__{int(time.time())}"
        run_dir = Path(args.runs_dir) / run_name
        if (run_dir / "checkpoints").exists():
            raise ConfigError(f"run folder {str(run_dir)!r} already has checkpoints: use --resume {run_dir}")
        with writing("the run folder", run_dir.parent):
            run_dir.mkdir(parents=True, exist_ok=True)
    write_metadata(run_dir, metadata, resumed_at)
    # SB3's CSV writer truncates the file it opens, hence a new one on resume
    csv_name = "progress.csv" if resumed_at is None else f"progress_resumed_at_{resumed_at}.csv"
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
    return run_dir, logger


def start_envs(
    args: Any, options: dict, env_state: dict | None, actor: RecurrentActor, device: torch.device, iteration: int
) -> tuple[VecEnv, dict, np.ndarray, torch.Tensor, deque, deque]:
    """`(vec env, next obs, next episode starts, actor hidden state, recent returns, recent wins)`:
    those of a checkpoint's `env_state`, saved for every vec env but subproc unless its envs pickle
    afresh, so that a resumed run continues its episodes exactly; else new envs, seeded by iteration."""
    if env_state is not None:
        vec_env = restore_vec_env(env_state["envs"], args.seed)
        hidden = torch.as_tensor(env_state["hidden"], device=device)
        return (vec_env, env_state["next_obs"], env_state["next_starts"], hidden, env_state["recent_returns"],
                env_state["recent_wins"])
    vec_env = make_vec_env(args.env, args.num_envs, args.seed + 1000 * iteration, args.vec_env, options=options)
    next_obs, hidden = vec_env.reset(), actor.initial_state(args.num_envs, device)
    return vec_env, next_obs, np.ones(args.num_envs, np.float32), hidden, deque(maxlen=20), deque(maxlen=20)


# ---- The critic's values of a rollout [2] -----------------------------------------------------------------


def critic_start_state(critic: torch.nn.Module, env_state: dict | None, n_envs: int, device: torch.device
                       ) -> torch.Tensor | None:
    """A recurrent critic's hidden state at the start of a run, carried through rollouts like the
    actor's: a checkpoint's (`env_state`, on --resume), else zeros; None for the MLP critic."""
    if not isinstance(critic, RecurrentCritic):
        return None
    if env_state is not None:
        return torch.as_tensor(env_state["critic_hidden"], device=device)
    return critic.initial_state(n_envs, device)


@torch.no_grad()
def final_state_value(critic: torch.nn.Module, final_state: torch.Tensor, hidden_row: torch.Tensor | None
                      ) -> torch.Tensor:
    """Normalised values `(N,)` of one env's final state at a time limit, for the bootstrap [5]; a
    recurrent critic continues the episode's state `hidden_row` `(1, N, H)`."""
    if isinstance(critic, RecurrentCritic):
        return critic(final_state[None, None], hidden_row, torch.zeros(1, 1, device=final_state.device))[0][0, 0]
    return critic(final_state)


@torch.no_grad()
def rollout_values(critic: torch.nn.Module, buffer: MultiAgentRolloutBuffer, step_values: list[torch.Tensor],
                   last_state: torch.Tensor, hidden: torch.Tensor | None, last_starts: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised values of every step of the rollout `(T, E, N)` and of the state after its last step
    `(E, N)`: the MLP critic's in one pass over the stored states; a recurrent critic's from the
    rollout's steps (`step_values`), then one step more from its `hidden` state (`last_starts` `(E,)`)."""
    if isinstance(critic, RecurrentCritic):
        return torch.stack(step_values), critic(last_state[None], hidden, last_starts[None])[0][0]
    return critic(torch.as_tensor(buffer.states, device=last_state.device)), critic(last_state)


# ---- The training state: saved, and read back on --resume ------------------------------------------------


def save_training_state(
    run_dir: Path,
    step: int,
    *,
    algo: str,
    args: Any,
    metadata: dict,
    arch: dict,
    actor: RecurrentActor,
    critic: torch.nn.Module,
    value_norm: ValueNormalizer,
    actor_optimizer: torch.optim.Optimizer,
    critic_optimizer: torch.optim.Optimizer,
    phase: int,
    iteration: int,
    evals: list,
    envs_now: tuple[VecEnv, dict, np.ndarray, torch.Tensor, deque, deque],
    extra_rngs: dict[str, np.random.Generator] | None = None,
    switch_iteration: int | None = None,
    critic_hidden: torch.Tensor | None = None,
) -> Path:
    """A checkpoint of everything `restore_training_state` reads back: the flags, provenance and
    architecture, the actor without its adapters (those go to adapters.pt in phase 2), the critic
    (with its adapters under --lora-critic), value normaliser, both optimisers, the counters (and
    the iteration phase 2 started at), the global RNG states and a script's own generators
    (`extra_rngs`), and the envs as `start_envs` returns them (with a recurrent critic's `critic_hidden`),
    where they can be pickled."""
    backbone = {
        "algo": algo,
        "args": asdict(args),
        "metadata": metadata,
        "arch": arch,
        "actor": {k: v for k, v in actor.state_dict().items() if ".lora_" not in k},
        "critic": critic.state_dict(),
        "value_norm": value_norm.state_dict(),
        "actor_optimizer": actor_optimizer.state_dict(),
        "critic_optimizer": critic_optimizer.state_dict(),
        "phase": phase,
        "global_step": step,
        "iteration": iteration,
        "switch_iteration": switch_iteration,
        "evals": evals,
        "rng": rng_state(),
        **{name: rng.bit_generator.state for name, rng in (extra_rngs or {}).items()},
        "lora": {
            "rank": args.rank,
            "alpha": args.lora_alpha,
            "layers": list(args.lora_layers),
            "init": args.lora_init,
            "full_rank": args.lora_full_rank,
            **options_record(args),
        },
    }
    vec_env, next_obs, next_starts, hidden, recent_returns, recent_wins = envs_now
    env_state = None
    if (snapshot := env_snapshot(vec_env)) is not None:
        env_state = {
            "envs": snapshot,
            "next_obs": next_obs,
            "next_starts": next_starts,
            "hidden": hidden.cpu().numpy(),
            "recent_returns": recent_returns,
            "recent_wins": recent_wins,
        }
        if critic_hidden is not None:
            env_state["critic_hidden"] = critic_hidden.cpu().numpy()
    return save_checkpoint(run_dir, step, backbone, lora_state_dict(actor) if phase == 2 else None, env_state)


def restore_training_state(
    resumed: Checkpoint,
    args: Any,
    arch: dict,
    metadata: dict,
    actor: RecurrentActor,
    critic: torch.nn.Module,
    value_norm: ValueNormalizer,
    actor_optimizer: torch.optim.Optimizer,
    critic_optimizer: torch.optim.Optimizer,
    extra_rngs: dict[str, np.random.Generator] | None = None,
) -> tuple[torch.optim.Optimizer, int, int, int, list, int | None]:
    """Load what `save_training_state` wrote into this run's networks, optimisers and RNGs, after
    checking that it fits (`arch`, and the phase-2 options of sb3_lorasa/beyond.py). A phase-2
    checkpoint's adapters are added first, as at the switch: that freezes the backbone, gives the
    actor its phase-2 optimiser and the critic its adapters. Returns `(actor optimiser, phase,
    global step, iteration, evals, the iteration phase 2 started at or None)`."""
    backbone, adapters = resumed.backbone, resumed.adapters
    what = f"--resume {args.resume}"
    check_compatible(backbone["arch"], arch, what)
    warn_version_changes(backbone.get("metadata"), metadata, what)
    if adapters:
        check_options(backbone.get("lora", {}), args, what)
        load_lora_state_dict(actor, adapters)
        actor_optimizer = phase2_actor_optimizer(actor, actor_optimizer, args)
        add_critic_lora(critic, critic_optimizer, args)
    load_backbone(actor, backbone["actor"], what)
    critic.load_state_dict(backbone["critic"])
    value_norm.load_state_dict(backbone["value_norm"])
    actor_optimizer.load_state_dict(backbone["actor_optimizer"])
    critic_optimizer.load_state_dict(backbone["critic_optimizer"])
    set_rng_state(backbone["rng"])
    for name, rng in (extra_rngs or {}).items():
        rng.bit_generator.state = backbone[name]
    evals = [tuple(e) for e in backbone.get("evals", [])]
    phase, step, iteration = backbone["phase"], backbone["global_step"], backbone["iteration"]
    return actor_optimizer, phase, step, iteration, evals, backbone.get("switch_iteration")


# ---- Logs of each iteration ------------------------------------------------------------------------------


def record_iteration(
    logger: Logger,
    stats: dict[str, list[float]],
    agent_entropy: list[float],
    buffer: MultiAgentRolloutBuffer,
    actor: RecurrentActor,
    critic: torch.nn.Module,
    phase: int,
    global_step: int,
    iteration: int,
) -> None:
    """One iteration's diagnostics: the mean of each loss statistic (`losses/<key>`), each agent's
    entropy (a collapse of one agent's exploration shows there), the actor's std per agent and adapter
    norms, the critic's explained variance over alive agents (as in the losses), parameter counts,
    the phase and the counters."""
    for key, history in stats.items():
        logger.record(f"losses/{key}", float(np.mean(history)))
    for i, value in enumerate(agent_entropy):
        logger.record(f"policy/entropy_agent{i}", value)
    for key, value in actor.diagnostics().items():
        logger.record(key, value)
    alive_rows = buffer.alive.reshape(buffer.buffer_size, -1) > 0
    logger.record(
        "losses/explained_variance", float(explained_variance(buffer.values[alive_rows], buffer.returns[alive_rows]))
    )
    logger.record("params/actor_trainable", count_parameters(actor, trainable_only=True))
    logger.record("params/trainable", count_parameters(actor, True) + count_parameters(critic, True))
    logger.record("params/total", count_parameters(actor) + count_parameters(critic))
    logger.record("phase", phase)
    logger.record("time/total_timesteps", global_step)
    logger.record("time/iterations", iteration)


def start_progress(args: Any, global_step: int, run_dir: Path, n_agents: int) -> tqdm:
    """The progress bar (shown with `--progress-bar`), and the run's first line on stderr."""
    progress = tqdm(
        total=args.total_timesteps, initial=global_step, unit="step", disable=not args.progress_bar, dynamic_ncols=True
    )
    print(
        f"run: {run_dir}  env: {args.env} ({n_agents} agents)  method: {method_name(args)}  "
        f"switch at: {args.switch_step if args.rank else '-'}",
        file=sys.stderr,
    )
    return progress


def show_progress(
    progress: tqdm, steps: int, iteration_start: float, phase: int, recent_returns: deque, recent_wins: deque
) -> None:
    """Advance the progress bar by an iteration's env steps, with its SPS and the recent return and win rate."""
    progress.update(steps)
    postfix = {"SPS": int(steps / (time.perf_counter() - iteration_start)), "phase": phase}
    if recent_returns:
        postfix["return"] = f"{np.mean(recent_returns):.2f}"
    if recent_wins:
        postfix["win"] = f"{np.mean(recent_wins):.2f}"
    progress.set_postfix(postfix)


def close_run(run_dir: Path, progress: tqdm, vec_env: VecEnv, logger: Logger, interrupted: bool, step: int) -> Path:
    """Close the progress bar, envs and logger; say on stderr how the run ended and where its checkpoint is."""
    progress.close()
    vec_env.close()
    logger.close()
    status = "interrupted" if interrupted else "done"
    print(f"{status}: {step} steps; checkpoint in {run_dir / 'checkpoints'}", file=sys.stderr)
    return run_dir


# ---- --eval-only -----------------------------------------------------------------------------------------


def eval_only(args: Any, args_type: type) -> Path:
    """Load a checkpoint, merge the adapters and evaluate deterministically (paper Algorithm 3), on
    `--env` where given (a PS checkpoint of another map with the same sizes: zero-shot transfer).
    `args_type` is the script's `Args`, which the checkpoint's flags are read into."""
    if not args.checkpoint:
        raise ConfigError("--eval-only needs --checkpoint RUN_DIR_OR_FOLDER")
    backbone, adapters, _ = load_checkpoint(args.checkpoint)
    what = f"--checkpoint {args.checkpoint}"
    foreign = set(backbone["args"]) - {f.name for f in fields(args_type)}
    if foreign:  # the other script's flags (A2PO's others_clip, MAPPO's ratio): its own script evaluates it
        algo = backbone.get("algo", "another script")
        raise ConfigError(f"{what} was trained by algos/{algo}_lora.py (its flags {', '.join(sorted(foreign))} "
                          f"are not this script's): evaluate it with python algos/{algo}_lora.py --eval-only")
    saved = eval_args(args, args_type(**backbone["args"]))
    env, spec, _ = open_env(saved.env, saved.max_allies, saved.max_enemies, "rgb_array" if args.capture_gif else None)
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
