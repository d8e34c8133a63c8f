"""The paper's analyses of a trained actor: weight norms, parameter sparsity, action distances.

    actor, backbone = load_actor("runs/<run>")        # backbone + adapters, as `--eval-only` builds it
    layer_norms(actor)                                # Frobenius norms per layer (shared, merged, delta)
    sparsity_comparison(actor)                        # % of |weights| >= 100 thresholds, shared vs delta
    delta_spectra(actor)                              # singular values of each dW_i, the rank of 90% energy
    kept_ranks(actor)                                 # --lora-target-rank: the rank each agent kept per layer
    action_distances(actor, "3m", episodes=10)        # (N, N) Wasserstein distances between agents
    actor_sizes(spec, rank=8, clusters=[0, 0, 1])     # (total, trainable) actor parameters per method

Notation: for an adaptable layer (`AgentLinear`, the GRU projections included) agent i uses
`W_i' = W[g(i)] + dW_i` with `dW_i = (alpha / r) B_i A_i` (`AgentLinear.delta_weight`). Under PS
`g(i) = 0` for every agent; under SePS / NPS `W[g(i)]` is the agent's cluster / own weight.
Only weight matrices are analysed: biases and LayerNorms carry no adapters.

`load_actor` is `sb3_lorasa.checkpoints.load_actor`, and `kept_ranks` is
`sb3_lorasa.adaptive_rank.kept_ranks`, re-exported here.
`benchmarks/policy_analysis.py` prints all three for a checkpoint as markdown tables.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from scipy.stats import wasserstein_distance

import envs
from sb3_lorasa.adaptive_rank import kept_ranks
from sb3_lorasa.checkpoints import load_actor
from sb3_lorasa.evaluation import policy_step
from sb3_lorasa.lora import AgentLinear, add_lora, agent_layers, count_parameters, merge_lora
from sb3_lorasa.networks import ACTOR_LAYERS, RecurrentActor, full_rank_layers
from sb3_lorasa.vec_envs import EnvSpec, make_array_env

__all__ = [
    "load_actor",
    "layer_norms",
    "sparsity_curve",
    "weight_values",
    "sparsity_comparison",
    "delta_spectra",
    "energy_rank",
    "kept_ranks",
    "pairwise_wasserstein",
    "collect_actions",
    "action_distances",
]


# ----------------------------------------------------------------------------------------------
# Frobenius norms (the paper's norm tables)
# ----------------------------------------------------------------------------------------------
def _base_weight(layer: AgentLinear) -> torch.Tensor:
    """`W[g(i)]` for every agent, shape `(n_agents, out, in)`."""
    return layer.weight.detach()[layer.group_of_agent]


@torch.no_grad()
def layer_norms(actor: torch.nn.Module) -> dict[str, dict[str, float]]:
    """Frobenius norms of every adaptable layer of `actor` (pass the unmerged actor).

    Returns `{layer name: {"shared", "merged", "delta", "rank"}}` in forward order:

        shared   mean over agents of ||W[g(i)]||_F   (= ||W||_F under PS, the paper's ||theta_shared||)
        merged   mean over agents of ||W[g(i)] + dW_i||_F                    (the paper's ||theta'||)
        delta    mean over agents of ||dW_i||_F                          (the paper's ||delta theta||)
        rank     the adapter rank r (0: no adapters; then merged = shared and delta = 0)
    """
    result = {}
    for name, layer in agent_layers(actor).items():
        base = _base_weight(layer)
        delta = layer.delta_weight().detach()

        def mean_norm(w: torch.Tensor) -> float:
            return float(torch.linalg.matrix_norm(w.double(), "fro").mean())

        result[name] = {
            "shared": mean_norm(base),
            "merged": mean_norm(base + delta),
            "delta": mean_norm(delta),
            "rank": layer.lora_rank,
        }
    return result


# ----------------------------------------------------------------------------------------------
# Spectra of the deltas (beyond the paper: how much of rank r each agent uses)
# ----------------------------------------------------------------------------------------------
def energy_rank(singular_values: np.ndarray, energy: float = 0.9) -> np.ndarray:
    """The smallest k whose k largest singular values hold `energy` of sum(s^2) (the squared
    Frobenius norm), per row of `singular_values` `(..., k)` sorted in descending order; 0 for a
    zero delta."""
    if not 0 < energy <= 1:
        raise ValueError(f"energy_rank: energy must be in (0, 1], got {energy}")
    s2 = np.asarray(singular_values, dtype=np.float64) ** 2
    total = s2.sum(-1, keepdims=True)
    # a relative slack of 1e-12 so that a spectrum meeting the energy exactly is not pushed one rank up
    held = np.cumsum(s2, -1) >= energy * total * (1 - 1e-12)
    return np.where(total[..., 0] > 0, held.argmax(-1) + 1, 0)


@torch.no_grad()
def delta_spectra(actor: torch.nn.Module, energy: float = 0.9) -> dict[str, dict[str, np.ndarray]]:
    """Per adapted layer, the singular values of each agent's delta dW_i and the rank that holds
    `energy` of its squared Frobenius norm: `{layer: {"singular_values": (N, min(out, in)),
    "energy_rank": (N,), "rank": r}}` in forward order (`rank` 0 marks a full-rank delta). An agent
    whose energy rank sits well below r trained fewer directions than its adapter allows."""
    result = {}
    for name, layer in agent_layers(actor).items():
        if not layer.adapted:
            continue
        s = torch.linalg.svdvals(layer.delta_weight().detach().double()).cpu().numpy()
        result[name] = {"singular_values": s, "energy_rank": energy_rank(s, energy), "rank": layer.lora_rank}
    return result


# ----------------------------------------------------------------------------------------------
# Sparsity (the paper's "Sparsity comparison" figure)
# ----------------------------------------------------------------------------------------------
def sparsity_curve(
    values: np.ndarray | torch.Tensor, n_thresholds: int = 100, thresholds: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """`(thresholds, percent)`: the share of `|values|` at or above each threshold, in percent.

    Exactly the paper's definition: flatten, take absolute values, `n_thresholds` evenly spaced
    thresholds from the minimum to the maximum of that array (both included), and for each
    threshold `t` the percentage `(array >= t).mean() * 100`. So `percent[0]` is 100 and
    `percent[-1]` is the share of entries equal to the maximum. Pass `thresholds` to evaluate the
    curve at given thresholds instead (e.g. the same ones for two arrays).
    """
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    a = np.sort(np.abs(np.asarray(values, dtype=np.float64)).ravel())
    if a.size == 0:
        raise ValueError("sparsity_curve: values is empty")
    if thresholds is None:
        if n_thresholds < 1:
            raise ValueError(f"sparsity_curve: n_thresholds must be >= 1, got {n_thresholds}")
        thresholds = np.linspace(a[0], a[-1], n_thresholds)  # the endpoints are exactly min and max
    thresholds = np.asarray(thresholds, dtype=np.float64)
    at_or_above = a.size - np.searchsorted(a, thresholds, side="left")  # count of entries >= t
    return thresholds, at_or_above / a.size * 100.0


@torch.no_grad()
def weight_values(actor: torch.nn.Module, layers: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`(shared, delta)`: the flattened entries of the shared weights and of the LoRA deltas.

    shared: every entry of `weight` (all groups, each once) of the chosen layers; delta: every
    entry of `dW_i` of every agent of those layers (empty when they have no adapters). The
    default layers are the adapted ones, or all adaptable layers when none has adapters.
    """
    all_layers = agent_layers(actor)
    if layers is None:
        adapted = [n for n, layer in all_layers.items() if layer.adapted]
        layers = adapted or list(all_layers)
    unknown = sorted(set(layers) - set(all_layers))
    if unknown:
        raise ValueError(f"weight_values: unknown layers {unknown}; available: {', '.join(all_layers)}")
    chosen = [all_layers[n] for n in layers]
    shared = np.concatenate([layer.weight.detach().double().cpu().numpy().ravel() for layer in chosen])
    deltas = [
        layer.delta_weight().detach().double().cpu().numpy().ravel() for layer in chosen if layer.adapted
    ]
    return shared, np.concatenate(deltas) if deltas else np.zeros(0)


def sparsity_comparison(actor: torch.nn.Module, n_thresholds: int = 100) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """`{"shared": (thresholds, percent), "delta": (thresholds, percent)}` for `actor`'s adapted layers.

    Each curve uses its own array's min..max thresholds, as in the paper. "delta" is left out when
    the actor has no adapters.
    """
    shared, delta = weight_values(actor)
    curves = {"shared": sparsity_curve(shared, n_thresholds)}
    if delta.size:
        curves["delta"] = sparsity_curve(delta, n_thresholds)
    return curves


# ----------------------------------------------------------------------------------------------
# Wasserstein distances between the agents' action distributions
# ----------------------------------------------------------------------------------------------
def pairwise_wasserstein(samples: Sequence[np.ndarray]) -> np.ndarray:
    """`(N, N)` matrix of 1-Wasserstein distances between the agents' empirical action samples.

    `samples[i]` holds agent i's actions: shape `(n_i,)` (discrete action indices, or one action
    dimension) or `(n_i, A)` (continuous). With several dimensions, the distance is the mean over
    dimensions of `scipy.stats.wasserstein_distance` between the per-dimension marginals. The
    matrix is symmetric with a zero diagonal; rows and columns of agents without samples are NaN.
    """
    arrays = [np.asarray(s, dtype=np.float64) for s in samples]
    arrays = [a.reshape(-1, 1) if a.ndim == 1 else a for a in arrays]
    dims = {a.shape[1] for a in arrays if a.size}
    if len(dims) > 1 or any(a.ndim != 2 for a in arrays):
        raise ValueError(f"pairwise_wasserstein: samples must all be (n,) or (n, A) with one A, got dims {dims}")
    n = len(arrays)
    dist = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            if arrays[i].shape[0] == 0 or arrays[j].shape[0] == 0:
                d = np.nan
            else:
                d = float(
                    np.mean([wasserstein_distance(arrays[i][:, k], arrays[j][:, k]) for k in range(arrays[i].shape[1])])
                )
            dist[i, j] = dist[j, i] = d
    for i in range(n):
        if arrays[i].shape[0] == 0:
            dist[i, i] = np.nan
    return dist


@torch.no_grad()
def collect_actions(
    actor: RecurrentActor,
    env: str | envs.ArrayEnv,
    episodes: int = 10,
    seed: int = 0,
    deterministic: bool = False,
    max_steps: int | None = None,
) -> list[np.ndarray]:
    """Run the merged policy (paper Algorithm 3) and return each agent's actions.

    Episode k resets the env with `seed + k`; the episodes stop early once `max_steps` env steps
    have run. Actions are sampled from the policy (`deterministic=False`, the behaviour the
    policy's distribution produces, masked to available actions) or greedy (argmax / Gaussian
    mean). Only steps where the agent is alive count (dead SMAC-style agents can only no-op).
    Discrete: agent i's entry is an `(n_i,)` array of action indices. Continuous: an `(n_i, A)`
    array of the actions sent to the env, i.e. clipped to the action bounds. Sampling draws from a
    torch generator seeded with `seed`; the global RNG state is left as it was.
    """
    if episodes < 1:
        raise ValueError(f"collect_actions: episodes must be >= 1, got {episodes}")
    env = make_array_env(env) if isinstance(env, str) else env
    spec = EnvSpec.of(env)
    if spec.n_agents != actor.n_agents:
        raise ValueError(f"collect_actions: the env has {spec.n_agents} agents, the actor {actor.n_agents}")
    policy = merge_lora(actor).eval()
    device = next(policy.parameters()).device
    per_agent: list[list[np.ndarray]] = [[] for _ in range(spec.n_agents)]
    steps = 0
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for episode in range(episodes):
            if max_steps is not None and steps >= max_steps:
                break
            obs, _ = env.reset(seed=seed + episode)
            hidden = policy.initial_state(1, device)
            start = torch.ones(1, 1, device=device)
            done = False
            while not done and (max_steps is None or steps < max_steps):
                env_action, hidden = policy_step(policy, obs, hidden, start, spec, deterministic)
                alive = np.asarray(obs.get("alive", np.ones(spec.n_agents)))
                for i in range(spec.n_agents):
                    if alive[i] > 0:
                        per_agent[i].append(env_action[i])
                obs, _, terminated, truncated, _ = env.step(env_action)
                done = terminated or truncated
                start = torch.zeros(1, 1, device=device)
                steps += 1
    shape = (0,) if spec.discrete else (0, spec.action_dim)
    return [np.asarray(a, dtype=np.float64) if a else np.zeros(shape) for a in per_agent]


def action_distances(
    actor: RecurrentActor,
    env: str | envs.ArrayEnv,
    episodes: int = 10,
    seed: int = 0,
    deterministic: bool = False,
    max_steps: int | None = None,
) -> np.ndarray:
    """`(N, N)` Wasserstein distances between the agents' action distributions under `actor`.

    `collect_actions` then `pairwise_wasserstein`. Default: sampled actions, which compare the
    policies' distributions rather than single greedy choices. Discrete actions are compared as
    distributions over the action *index* (the paper's measure): the distance depends on how the
    env numbers its actions (combat maps: 0 no-op, 1 stop, 2-5 moves, 6+ attack target k), so two
    agents that attack different targets differ more than two that move in different directions.
    Continuous: the mean over action dimensions of the per-dimension distances.
    """
    return pairwise_wasserstein(collect_actions(actor, env, episodes, seed, deterministic, max_steps))


# ----------------------------------------------------------------------------------------------
# Parameter counts (the paper's Figure 3 (1))
# ----------------------------------------------------------------------------------------------
def actor_sizes(spec: EnvSpec, rank: int, clusters: list[int], full_rank: str = "narrow") -> dict[str, tuple[int, int]]:
    """(total, trainable) actor parameters per method; LoRA rows count the phase-2 actor as MAPPO's
    default builds it (`full_rank`: `--lora-full-rank`; a full-rank delta counts the out x in it stores)."""
    sizes = {}
    for method, sharing, lora in [
        ("PS", "ps", False),
        ("NPS", "nps", False),
        ("MTL", "mtl", False),
        ("SePS", "seps", False),
        ("PS+LoRA", "ps", True),
        ("SePS+LoRA", "seps", True),
    ]:
        actor = RecurrentActor(spec.obs_dim, spec.n_agents, spec.action_dim, spec.discrete, 64, sharing, clusters)
        if lora:
            add_lora(actor, rank, full_rank=full_rank_layers(actor, rank, full_rank, ACTOR_LAYERS))
        sizes[method] = (count_parameters(actor), count_parameters(actor, trainable_only=True))
    return sizes
