"""The critic's forward (LayerNorm and fc1 once per state) against its definition (one row per agent).

    python benchmarks/critic_forward.py             # about a minute
    python benchmarks/critic_forward.py --envs MMM2 --rounds 9
    python benchmarks/critic_forward.py --critic recurrent --envs walker3x2 MMM2   # the preset's critic

`Critic.forward` and `Critic.forward_by_definition` give the same values (tests/test_networks.py),
and so do `RecurrentCritic`'s (`--critic recurrent`, with LayerNorm after every layer as the preset
has it). For each env this times both on the states of one update at the paper's rollout shape
(MaMuJoCo 16 x 250 = 4000 states, combat maps 10 x 320 = 3200; the recurrent critic's in chunks of 10
steps from zero hidden states), without autograd (a rollout's values) and forward + backward (an
update's minibatch), one torch thread; they take turns for `--rounds` rounds, and a cell is the
median in ms, with definition / forward in brackets.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import envs
from sb3_lorasa.networks import Critic, RecurrentCritic
from sb3_lorasa.vec_envs import EnvSpec, make_array_env


def timed(fn, repeats: int) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats * 1e3


def measure(critic: Critic | RecurrentCritic, state: torch.Tensor, rounds: int) -> dict[str, float]:
    """Median ms of the definition and the forward, without autograd and with a backward, in turns."""
    forward, definition = critic, critic.forward_by_definition
    if isinstance(critic, RecurrentCritic):  # (T, B, S) chunks, from zero hidden states, no episode starts
        state = state.reshape(10, -1, state.shape[-1])
        hidden, starts = critic.initial_state(state.shape[1]), torch.zeros(state.shape[:2])

        def forward(s: torch.Tensor) -> torch.Tensor:
            return critic(s, hidden, starts)[0]

        def definition(s: torch.Tensor) -> torch.Tensor:
            return critic.forward_by_definition(s, hidden, starts)[0]

    def no_grad(f) -> None:
        with torch.no_grad():
            f(state)

    def with_backward(f) -> None:
        critic.zero_grad()
        f(state).sum().backward()

    cases = {"def": (no_grad, definition), "fwd": (no_grad, forward),
             "def+bwd": (with_backward, definition), "fwd+bwd": (with_backward, forward)}
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(rounds):
        for key, (how, f) in cases.items():
            times[key].append(timed(lambda how=how, f=f: how(f), 5))
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["walker3x2", "halfcheetah2x3", "3m", "2s3z", "3s5z", "MMM2"])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--critic", choices=["mlp", "recurrent"], default="mlp")
    opts = parser.parse_args()
    torch.set_num_threads(1)
    print("| env | agents | state | states | no grad: definition | no grad: forward | "
          "forward + backward: definition | forward + backward: forward |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for env in opts.envs:
        spec = EnvSpec.of(make_array_env(env))
        torch.manual_seed(0)
        critic = (Critic(spec.state_dim, spec.n_agents) if opts.critic == "mlp"
                  else RecurrentCritic(spec.state_dim, spec.n_agents, layer_norm="every-layer"))
        rows = 4000 if envs.is_mamujoco(env) else 3200
        m = measure(critic, torch.randn(rows, spec.state_dim), opts.rounds)
        print(f"| {env} | {spec.n_agents} | {spec.state_dim} | {rows} | {m['def']:.2f} | {m['fwd']:.2f} "
              f"({m['def'] / m['fwd']:.1f}x) | {m['def+bwd']:.2f} | {m['fwd+bwd']:.2f} "
              f"({m['def+bwd'] / m['fwd+bwd']:.1f}x) |", flush=True)


if __name__ == "__main__":
    main()
