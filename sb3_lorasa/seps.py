"""Selective parameter sharing (SePS): which agents share one network.

Before training, SePS (Christianos et al., 2021) groups agents by how the world responds to them:

    transitions = collect_transitions(vec_env, spec, steps=200, seed=0)    # the initial policy's data
    embeddings = agent_embeddings(transitions, spec.n_agents, seed=0)      # (N, latent), one row per agent
    clusters = cluster_agents(embeddings)                                  # e.g. [0, 0, 1, 1, 1]
    actor = RecurrentActor(..., sharing="seps", clusters=clusters)         # one network per cluster

or `seps_clusters("2s3z", n_envs=4, steps=200, seed=0)` for all three steps. The embedding of an
agent is the mean of a VAE encoder that maps the agent's one-hot id to a latent from which a decoder
predicts the agent's next observation and reward given its action (see below); k-means then
clusters the embeddings, with k chosen by silhouette score unless given.

One departure from SePS: the decoder sees the agent's action but not its observation. Combat
observations carry the agent's own unit-type one-hot, so a decoder that reads the observation can
predict every agent without the latent; measured on 2s3z, that VAE's KL term falls to 0 and the
clusters come out arbitrary. Without the observation, the latent has to carry what sets the agent's
transitions apart (type, place in the formation), and 2s3z separates into stalkers and zealots.
"""

from __future__ import annotations

import numpy as np
import torch
from sklearn.cluster import KMeans
from sklearn.metrics import silhouette_score
from stable_baselines3.common.vec_env import VecEnv
from torch import nn

from sb3_lorasa.vec_envs import EnvSpec, make_array_env, make_vec_env


def collect_transitions(vec_env: VecEnv, spec: EnvSpec, steps: int, seed: int) -> dict[str, np.ndarray]:
    """Roll out the initial policy for `steps` vec-env steps and record every agent's transitions.

    The initial policy is taken to be uniform random: uniform over the legal actions (from the action
    mask) for discrete actions, uniform within the bounds for continuous ones. An untrained actor,
    whose head starts with orthogonal gain 0.01, is close to that: near-equal logits, means near 0.

    Returns arrays with leading axes `(T, E, N)` (steps, envs, agents):
        obs (T, E, N, D), next_obs (T, E, N, D): observation before and after the step (at an
            episode end, `next_obs` is the final observation, not the reset one);
        actions (T, E, N) int64 for discrete actions, (T, E, N, A) float32 for continuous ones;
        rewards (T, E, N): the team reward, repeated for every agent;
        alive (T, E, N): 1 where the agent acted at step t (rows with 0 carry no information);
        action_masks (T, E, N, A), discrete actions only: the legal actions at step t.
    """
    rng = np.random.default_rng(seed)
    n_envs = vec_env.num_envs
    record: dict[str, list[np.ndarray]] = {key: [] for key in ("obs", "next_obs", "actions", "rewards", "alive")}
    if spec.discrete:
        record["action_masks"] = []
    obs = vec_env.reset()
    for _ in range(steps):
        if spec.discrete:
            masks = obs["action_mask"]
            # argmax of i.i.d. uniforms over the legal entries is a uniform draw among them
            actions = np.argmax(np.where(masks > 0, rng.random(masks.shape), -1.0), axis=-1)
            record["action_masks"].append(masks)
        else:
            size = (n_envs, *spec.action_low.shape)
            actions = rng.uniform(spec.action_low, spec.action_high, size).astype(np.float32)
        next_obs, rewards, dones, infos = vec_env.step(actions)
        final_obs = next_obs["obs"].copy()
        for e in np.flatnonzero(dones):
            final_obs[e] = infos[e]["terminal_observation"]["obs"]
        record["obs"].append(obs["obs"])
        record["next_obs"].append(final_obs)
        record["actions"].append(actions)
        record["rewards"].append(np.repeat(rewards[:, None], spec.n_agents, axis=1).astype(np.float32))
        record["alive"].append(obs["alive"])
        obs = next_obs
    return {key: np.stack(values) for key, values in record.items()}


class AgentVAE(nn.Module):
    """Encoder: one-hot agent id `(B, N)` -> latent mean and log-variance `(B, latent)`.
    Decoder: `[latent, action features]` `(B, latent + A)` -> predicted `[next_obs, reward]` `(B, D + 1)`."""

    def __init__(self, n_agents: int, in_dim: int, out_dim: int, latent_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(n_agents, hidden), nn.ReLU(), nn.Linear(hidden, 2 * latent_dim))
        self.decoder = nn.Sequential(
            nn.Linear(latent_dim + in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, out_dim),
        )

    def encode(self, agent_onehot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_var = self.encoder(agent_onehot).chunk(2, dim=-1)
        return mean, log_var

    def forward(
        self, agent_onehot: torch.Tensor, actions: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`(prediction, mean, log_var)`; `noise` `(B, latent)` is the reparameterisation's N(0, I) draw."""
        mean, log_var = self.encode(agent_onehot)
        z = mean + torch.exp(0.5 * log_var) * noise
        return self.decoder(torch.cat([z, actions], dim=-1)), mean, log_var


def _standardise(x: np.ndarray) -> np.ndarray:
    return (x - x.mean(0)) / (x.std(0) + 1e-6)


def agent_embeddings(
    transitions: dict[str, np.ndarray],
    n_agents: int,
    latent_dim: int = 4,
    epochs: int = 50,
    batch_size: int = 256,
    lr: float = 1e-3,
    kl_weight: float = 1e-2,
    seed: int = 0,
) -> np.ndarray:
    """Train an `AgentVAE` on the live agents' transitions; return the encoder means `(N, latent_dim)`.

    Actions and targets are standardised per feature so that no observation feature dominates the
    loss by its scale. Deterministic for a seed; the global torch RNG and thread count are left as
    they were (training runs on one thread: for a net this small, more threads only add overhead,
    and on a busy 2-core machine they made each update 25x slower).
    """
    alive = transitions["alive"].reshape(-1, n_agents) > 0  # (T*E, N)
    agent_ids = np.broadcast_to(np.arange(n_agents), alive.shape)[alive]
    next_obs = transitions["next_obs"].reshape(-1, n_agents, transitions["next_obs"].shape[-1])[alive]  # (rows, D)
    rewards = transitions["rewards"].reshape(-1, n_agents)[alive]
    actions = transitions["actions"]
    if "action_masks" in transitions:  # discrete: one-hot actions
        n_actions = transitions["action_masks"].shape[-1]
        actions = np.eye(n_actions, dtype=np.float32)[actions.reshape(-1, n_agents)[alive]]
    else:
        actions = actions.reshape(-1, n_agents, actions.shape[-1])[alive]

    targets = np.concatenate([_standardise(next_obs), _standardise(rewards[:, None])], axis=1)
    actions_t = torch.as_tensor(_standardise(actions), dtype=torch.float32)
    targets_t = torch.as_tensor(targets, dtype=torch.float32)
    onehot = torch.eye(n_agents)[torch.as_tensor(agent_ids)]

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            vae = AgentVAE(n_agents, actions_t.shape[1], targets.shape[1], latent_dim)
            optimizer = torch.optim.Adam(vae.parameters(), lr=lr)
            for _ in range(epochs):
                for batch in torch.randperm(len(actions_t)).split(batch_size):
                    noise = torch.randn(len(batch), latent_dim)
                    prediction, mean, log_var = vae(onehot[batch], actions_t[batch], noise)
                    reconstruction = (prediction - targets_t[batch]).pow(2).sum(-1).mean()
                    kl = 0.5 * (mean.pow(2) + log_var.exp() - 1.0 - log_var).sum(-1).mean()
                    optimizer.zero_grad()
                    (reconstruction + kl_weight * kl).backward()
                    optimizer.step()
            with torch.no_grad():
                mean, _ = vae.encode(torch.eye(n_agents))
    finally:
        torch.set_num_threads(threads)
    return mean.numpy()


def _first_appearance(labels: np.ndarray) -> list[int]:
    """Renumber cluster labels so that groups are numbered in the order agents first appear."""
    order: dict[int, int] = {}
    return [order.setdefault(int(label), len(order)) for label in labels]


def cluster_agents(embeddings: np.ndarray, k: int | None = None, max_k: int = 8, seed: int = 0) -> list[int]:
    """K-means group id per agent for embeddings `(N, latent)`; agent 0 is in group 0.

    Without `k`, the k in [2, min(max_k, N - 1)] with the best silhouette score is taken. If no k
    fits (fewer than two distinct embeddings), every agent shares one group.
    """
    n_agents = len(embeddings)
    if k is not None:
        if not 1 <= k <= n_agents:
            raise ValueError(f"k must be between 1 and the number of agents ({n_agents}), got {k}")
        return _first_appearance(KMeans(k, n_init=10, random_state=seed).fit_predict(embeddings))
    n_distinct = len(np.unique(embeddings, axis=0))
    best_labels, best_score = np.zeros(n_agents, dtype=int), -np.inf
    for k in range(2, min(max_k, n_agents - 1, n_distinct) + 1):
        labels = KMeans(k, n_init=10, random_state=seed).fit_predict(embeddings)
        score = silhouette_score(embeddings, labels)
        if score > best_score:
            best_labels, best_score = labels, score
    return _first_appearance(best_labels)


def seps_clusters(
    env_id: str, n_envs: int = 4, steps: int = 200, seed: int = 0, k: int | None = None
) -> list[int]:
    """Collect the initial policy's transitions on `env_id`, embed the agents and cluster them.

    Refuses envs with fewer than 3 agents: the paper does not run SePS on two-agent scenarios, and
    with two agents the only choices are full sharing (PS) and no sharing (NPS).
    """
    spec = EnvSpec.of(make_array_env(env_id))
    if spec.n_agents < 3:
        raise ValueError(f"SePS needs at least 3 agents to cluster; {env_id} has {spec.n_agents}")
    vec_env = make_vec_env(env_id, n_envs, seed)
    try:
        transitions = collect_transitions(vec_env, spec, steps, seed)
    finally:
        vec_env.close()
    return cluster_agents(agent_embeddings(transitions, spec.n_agents, seed=seed), k=k, seed=seed)
