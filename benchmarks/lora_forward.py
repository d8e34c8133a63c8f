"""Forward+backward time of an actor-sized stack of agent-indexed layers, every variant side by side.

The stack has the paper's actor layer sizes (hidden 64, LoRA rank 8), 7 linear layers:

    fc1 (obs -> 64), fc2 (64 -> 64), fc3 (64 -> 64),
    GRU input projection (64 -> 192), GRU hidden projection (64 -> 192), fc6 (64 -> 64), head (64 -> act)

It is a plain feed-forward stack, not a recurrent one: the two GRU projections are treated as two
linear layers applied to the same 64-d activation `h` (one GRU cell step with `h_prev = h`, gates
as in `torch.nn.GRU`), so every variant runs exactly 7 linear layers on `rows * n_agents` rows.
ReLU between the other layers. Input `(rows, n_agents, obs_dim)` requires grad, so backward runs
through every layer in every variant; each step is `torch.autograd.grad(loss, [x] + trainable)`,
which also fails loudly if a trainable parameter were left out of the graph.

Variants (the same parameter values wherever they share a meaning; outputs are checked to agree):

    PS         AgentLinear(n_groups=1), no adapters; trains the shared weights
    LoRA bmm   AgentLinear + add_lora as implemented in sb3_lorasa/lora.py: per-agent weights
               W + s B_i A_i formed in the forward, one bmm per layer; trains A, B only
    LoRA thin  written here for comparison: shared F.linear plus s * (x A_i^T) B_i^T as two bmm
               (activations kept agent-major, its best layout); trains A, B only
    merged     merge_lora(LoRA model): plain per-agent weights, frozen; gradient w.r.t. input only
    NPS        AgentLinear(n_groups=n_agents); trains all per-agent weights
    loop       naive: a Python loop over agents, one nn.Linear (frozen) + its own A, B per agent

Times are the median of `--repeats` timed steps after `--warmup` untimed ones (variants take
turns within each repeat), in ms per forward+backward step; ratios are to PS at the same agent count.

    python benchmarks/lora_forward.py            # full run (about 70 s on one CPU thread)
    python benchmarks/lora_forward.py --quick    # seconds, for a smoke test
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from sb3_lorasa.lora import AgentLinear, add_lora, merge_lora

HIDDEN = 64
LAYER_NAMES = ("fc1", "fc2", "fc3", "gru_in", "gru_hid", "fc6", "head")


def layer_sizes(obs_dim: int, act_dim: int) -> list[tuple[int, int]]:
    h = HIDDEN
    return [(obs_dim, h), (h, h), (h, h), (h, 3 * h), (h, 3 * h), (h, h), (h, act_dim)]


def actor_body(layers: list[Callable[[torch.Tensor], torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
    """The 7-layer structure every variant shares; only the linear maps differ."""
    fc1, fc2, fc3, gru_in, gru_hid, fc6, head = layers
    h = torch.relu(fc3(torch.relu(fc2(torch.relu(fc1(x))))))
    x_r, x_z, x_n = gru_in(h).chunk(3, dim=-1)
    h_r, h_z, h_n = gru_hid(h).chunk(3, dim=-1)
    r, z = torch.sigmoid(x_r + h_r), torch.sigmoid(x_z + h_z)
    h = (1.0 - z) * torch.tanh(x_n + r * h_n) + z * h
    return head(torch.relu(fc6(h)))


class AgentStack(nn.Module):
    """The stack built from `AgentLinear` (PS, NPS, LoRA bmm, merged); input `(rows, N, obs)`."""

    def __init__(self, obs_dim: int, act_dim: int, n_agents: int, n_groups: int) -> None:
        super().__init__()
        for name, (i, o) in zip(LAYER_NAMES, layer_sizes(obs_dim, act_dim), strict=True):
            setattr(self, name, AgentLinear(i, o, n_agents, n_groups))

    def layers(self) -> list[AgentLinear]:
        return [getattr(self, name) for name in LAYER_NAMES]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return actor_body(self.layers(), x)


class ThinLoRAStack(nn.Module):
    """LoRA as two thin matmuls on top of the shared layer, reading the parameters of a LoRA `AgentStack`.

    Activations are kept agent-major `(N, rows, features)` so that F.linear and both bmm run on
    contiguous tensors without copies; the input and output are transposed once.
    """

    def __init__(self, lora_stack: AgentStack) -> None:
        super().__init__()
        self.src = lora_stack

    @staticmethod
    def _linear(layer: AgentLinear) -> Callable[[torch.Tensor], torch.Tensor]:
        def apply(x: torch.Tensor) -> torch.Tensor:  # x: (N, rows, in)
            base = F.linear(x, layer.weight[0], layer.bias[0])
            low = torch.bmm(torch.bmm(x, layer.lora_A.transpose(1, 2)), layer.lora_B.transpose(1, 2))
            return base + layer.scaling * low
        return apply

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        layers = [self._linear(layer) for layer in self.src.layers()]
        return actor_body(layers, x.transpose(0, 1)).transpose(0, 1)


class LoopLoRAStack(nn.Module):
    """The naive form: per agent, its own nn.Linear layers (frozen) and A, B; a Python loop over agents."""

    def __init__(self, lora_stack: AgentStack) -> None:
        super().__init__()
        self.agents = nn.ModuleList()
        self.scalings = [layer.scaling for layer in lora_stack.layers()]
        for i in range(lora_stack.fc1.n_agents):
            agent = nn.Module()
            agent.linears = nn.ModuleList()
            agent.A, agent.B = nn.ParameterList(), nn.ParameterList()
            for layer in lora_stack.layers():
                lin = nn.Linear(layer.in_features, layer.out_features)
                with torch.no_grad():
                    lin.weight.copy_(layer.weight[0])
                    lin.bias.copy_(layer.bias[0])
                lin.requires_grad_(False)
                agent.linears.append(lin)
                agent.A.append(nn.Parameter(layer.lora_A[i].detach().clone()))
                agent.B.append(nn.Parameter(layer.lora_B[i].detach().clone()))
            self.agents.append(agent)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outputs = []
        for i, agent in enumerate(self.agents):
            layers = [
                (lambda v, lin=lin, A=A, B=B, s=s: lin(v) + s * F.linear(F.linear(v, A), B))
                for lin, A, B, s in zip(agent.linears, agent.A, agent.B, self.scalings, strict=True)
            ]
            outputs.append(actor_body(layers, x[:, i]))
        return torch.stack(outputs, dim=1)


def build_variants(obs_dim: int, act_dim: int, n_agents: int, rank: int) -> dict[str, nn.Module]:
    torch.manual_seed(0)
    ps = AgentStack(obs_dim, act_dim, n_agents, n_groups=1)
    lora = add_lora(copy.deepcopy(ps), rank)
    with torch.no_grad():  # nonzero B so that the adapters change the output and the check means something
        for layer in lora.layers():
            layer.lora_B.normal_(0.0, 0.05)
    return {
        "PS": ps,
        "LoRA bmm": lora,
        "LoRA thin": ThinLoRAStack(lora),
        "merged": merge_lora(lora),
        "NPS": AgentStack(obs_dim, act_dim, n_agents, n_groups=n_agents),
        "loop": LoopLoRAStack(lora),
    }


def check_outputs_agree(variants: dict[str, nn.Module], x: torch.Tensor) -> None:
    with torch.no_grad():
        ref = variants["LoRA bmm"](x)
        for name in ("LoRA thin", "merged", "loop"):
            err = (variants[name](x) - ref).abs().max().item()
            if err > 1e-4:
                raise AssertionError(f"{name} disagrees with LoRA bmm: max abs diff {err:.2e}")


def make_step(model: nn.Module, x: torch.Tensor) -> Callable[[], None]:
    """One forward+backward step: gradient w.r.t. the input and the model's trainable parameters."""
    inputs = [x] + [p for p in model.parameters() if p.requires_grad]
    grad_out = torch.randn_like(model(x).detach())  # a fixed random upstream gradient

    def step() -> None:
        loss = (model(x) * grad_out).sum()
        torch.autograd.grad(loss, inputs)
    return step


def time_steps(steps: dict[str, Callable[[], None]], warmup: int, repeats: int) -> dict[str, float]:
    """Median ms per step. The variants take turns within each repeat, so slow drifts of the
    machine hit all of them alike and the ratios stay stable."""
    for _ in range(warmup):
        for step in steps.values():
            step()
    times: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(repeats):
        for name, step in steps.items():
            start = time.perf_counter()
            step()
            times[name].append(time.perf_counter() - start)
    return {name: 1000.0 * statistics.median(t) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 4, 8, 16, 32], help="agent counts to run")
    parser.add_argument("--rows", type=int, default=2048, help="rows per agent (batch * time steps)")
    parser.add_argument("--obs-dim", type=int, default=32)
    parser.add_argument("--act-dim", type=int, default=6)
    parser.add_argument("--rank", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--quick", action="store_true", help="a fast smoke run: fewer rows, agents and repeats")
    args = parser.parse_args()
    if args.quick:
        args.agents, args.rows, args.warmup, args.repeats = [2, 8], 256, 1, 3

    torch.set_num_threads(args.threads)
    names = ["PS", "LoRA bmm", "LoRA thin", "merged", "NPS", "loop"]
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.rows} rows per agent, "
          f"hidden {HIDDEN}, rank {args.rank}, obs {args.obs_dim}, act {args.act_dim}, "
          f"median of {args.repeats} after {args.warmup} warm-up; ms per forward+backward (ratio to PS)\n")
    print("| agents | " + " | ".join(names) + " |")
    print("|---:|" + "---:|" * len(names))
    results = {}
    for n in args.agents:
        variants = build_variants(args.obs_dim, args.act_dim, n, args.rank)
        x = torch.randn(args.rows, n, args.obs_dim, requires_grad=True)
        check_outputs_agree(variants, x)
        ms = time_steps({name: make_step(variants[name], x) for name in names}, args.warmup, args.repeats)
        results[n] = ms
        cells = [f"{ms['PS']:.1f}"] + [f"{ms[k]:.1f} ({ms[k] / ms['PS']:.2f}x)" for k in names[1:]]
        print(f"| {n} | " + " | ".join(cells) + " |", flush=True)

    if 8 in results:
        ms = results[8]
        vs_ps, vs_loop = ms["LoRA bmm"] / ms["PS"], ms["loop"] / ms["LoRA bmm"]
        print(f"\nGoals at 8 agents: LoRA bmm / PS = {vs_ps:.2f}x (goal <= 1.3x: "
              f"{'met' if vs_ps <= 1.3 else 'MISSED'}); loop / LoRA bmm = {vs_loop:.1f}x "
              f"(goal >= 3x: {'met' if vs_loop >= 3 else 'MISSED'})")


if __name__ == "__main__":
    main()
