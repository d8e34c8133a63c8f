"""The paper's analyses of one trained actor, printed as markdown tables.

    python benchmarks/policy_analysis.py --checkpoint runs/<run>
    python benchmarks/policy_analysis.py --checkpoint runs/<run> --episodes 20 --deterministic

1. Frobenius norms per adaptable layer: the shared weight ||W||, the merged per-agent weights
   ||W + dW_i|| and the LoRA deltas ||dW_i|| (both means over agents), as in the paper's norm tables.
2. Sparsity: % of |entries| >= each of 100 evenly spaced thresholds between the array's min and
   max, for the shared weights and for the LoRA deltas of the adapted layers (the paper's figure);
   printed at 10 of the 100 thresholds.
3. Spectra of the deltas (beyond the paper): per adapted layer and agent, the rank whose singular
   values hold 90% of ||dW_i||_F^2, against the adapter's rank r; `--spectra-figure PATH` draws the
   singular values of every agent's delta, one panel per layer.
4. Ranks kept (`--lora-target-rank`, beyond the paper): per layer in SVD form, the rank each agent
   kept after pruning, against the initial rank r.
5. Wasserstein distances between the agents' action distributions, from episodes of the merged
   policy (sampled actions unless --deterministic; see sb3_lorasa/analysis.py).

Works on checkpoints of algos/mappo_lora.py and algos/a2po_lora.py; a checkpoint from before the
LoRA switch has no adapters, so its deltas are zero and the delta sparsity column is left out.
It reads only backbone.pt and adapters.pt, as weights (torch.load(weights_only=True)), so it is
safe on checkpoints from anyone.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a file from a source checkout

import numpy as np

from sb3_lorasa.analysis import (
    action_distances,
    delta_spectra,
    kept_ranks,
    layer_norms,
    load_actor,
    sparsity_comparison,
)
from sb3_lorasa.errors import ConfigError

SUMMARY_POINTS = 10  # thresholds of the 100 shown in the sparsity table
PAPER_NAMES = {  # the row labels of the paper's norm tables
    "fc1": "Linear 1",
    "fc2": "Linear 2",
    "fc3": "Linear 3",
    "gru.input_proj": "GRU x proj 4",
    "gru.hidden_proj": "GRU h proj 5",
    "fc6": "Linear 6",
    "head": "Linear 7",
    "head.mean": "Linear 7 (mean)",
    "head.std_logit": "Linear 7 (std)",
}


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def norms_table(norms: dict[str, dict[str, float]]) -> str:
    rows = [
        [
            name,
            PAPER_NAMES.get(name, ""),
            str(v["rank"]),
            f"{v['shared']:.4f}",
            f"{v['merged']:.4f}",
            f"{v['delta']:.4f}",
        ]
        for name, v in norms.items()
    ]
    return markdown_table(
        ["layer", "paper", "rank", "‖W‖_F shared", "‖W + ΔW_i‖_F merged (mean)", "‖ΔW_i‖_F delta (mean)"], rows
    )


def sparsity_table(curves: dict[str, tuple[np.ndarray, np.ndarray]], n_thresholds: int) -> str:
    picks = np.unique(np.linspace(0, n_thresholds - 1, min(SUMMARY_POINTS, n_thresholds)).round().astype(int))
    header = ["threshold #"]
    for key in curves:
        header += [f"{key}: threshold", f"{key}: % >= threshold"]
    rows = []
    for k in picks:
        row = [f"{k + 1}/{n_thresholds}"]
        for thresholds, percent in curves.values():
            row += [f"{thresholds[k]:.3g}", f"{percent[k]:.3g}"]
        rows.append(row)
    return markdown_table(header, rows)


def spectra_table(spectra: dict[str, dict[str, np.ndarray]]) -> str:
    rows = []
    for name, v in spectra.items():
        s = v["singular_values"]
        top_share = (s[:, 0] ** 2 / np.maximum((s**2).sum(-1), 1e-300)).mean()
        rows.append([name, PAPER_NAMES.get(name, ""), str(v["rank"] or "full"), str(s.shape[1]),
                     " / ".join(str(int(k)) for k in v["energy_rank"]), f"{top_share:.2f}"])
    return markdown_table(["layer", "paper", "r", "min(out, in)", "90%-energy rank (agent 0 / 1 / ...)",
                           "energy in the top direction (mean over agents)"], rows)


def plot_spectra(spectra: dict[str, dict[str, np.ndarray]], title: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(spectra)
    cols = min(len(names), 4)
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.8 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        rank = spectra[name]["rank"]
        s = spectra[name]["singular_values"][:, : rank or None]  # beyond r the singular values are zero
        for i, agent in enumerate(s):
            ax.semilogy(np.arange(1, len(agent) + 1), np.maximum(agent, 1e-12), marker="o", ms=3, label=f"agent {i}")
        ax.set_title(f"{name} (r = {rank or 'full'})", fontsize=9)
        ax.set_xlabel("k", fontsize=8)
        ax.set_xticks(np.arange(1, s.shape[1] + 1, max(1, s.shape[1] // 8)))
    for ax in axes.flat[len(names):]:
        ax.axis("off")
    axes.flat[0].set_ylabel("singular value of dW_i")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def kept_rank_table(kept: dict[str, dict]) -> str:
    rows = [[name, PAPER_NAMES.get(name, ""), str(v["rank"]), " / ".join(str(int(k)) for k in v["kept"]),
             f"{v['kept'].mean():.2f}"] for name, v in kept.items()]
    total = sum(int(v["kept"].sum()) for v in kept.values())
    rows.append(["all", "", str(sum(v["rank"] * len(v["kept"]) for v in kept.values())), f"{total} kept in all", ""])
    return markdown_table(["layer", "paper", "r", "kept rank (agent 0 / 1 / ...)", "mean over agents"], rows)


def distance_table(dist: np.ndarray) -> str:
    n = dist.shape[0]
    rows = [[f"agent {i}"] + [f"{dist[i, j]:.4f}" for j in range(n)] for i in range(n)]
    return markdown_table([""] + [f"agent {j}" for j in range(n)], rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="run dir or checkpoint folder")
    parser.add_argument("--episodes", type=int, default=10, help="episodes for the action distances")
    parser.add_argument("--max-steps", type=int, default=None, help="stop collecting actions after this many steps")
    parser.add_argument("--seed", type=int, default=0, help="env reset seeds seed, seed+1, ... and sampling seed")
    parser.add_argument("--deterministic", action="store_true", help="greedy actions instead of sampled ones")
    parser.add_argument("--thresholds", type=int, default=100, help="number of sparsity thresholds")
    parser.add_argument("--spectra-figure", type=Path, help="write the deltas' singular values as a PNG here")
    args = parser.parse_args()
    if args.episodes < 1 or args.thresholds < 1:
        sys.exit("error: --episodes and --thresholds must be >= 1")

    try:
        actor, backbone = load_actor(args.checkpoint)
    except ConfigError as err:
        sys.exit(f"error: {err}")
    arch, lora = backbone["arch"], backbone.get("lora", {})
    adapted = any(v["rank"] for v in layer_norms(actor).values())
    method = arch["sharing"] + (f"+lora{lora.get('rank')}" if adapted else "")
    print(
        f"# Policy analysis: {arch['env']}, {backbone.get('algo', '?')} {method}, "
        f"step {backbone.get('global_step', '?')} ({arch['n_agents']} agents)\n"
    )

    print("## Frobenius norms per layer\n")
    print(norms_table(layer_norms(actor)) + "\n")

    curves = sparsity_comparison(actor, args.thresholds)
    which = "adapted" if adapted else "adaptable (no adapters yet)"
    print(f"## Sparsity: % of |weights| >= threshold ({args.thresholds} thresholds from min to max, {which} layers)\n")
    print(sparsity_table(curves, args.thresholds) + "\n")

    spectra = delta_spectra(actor)
    if spectra:
        print("## Spectra of the deltas: the rank that holds 90% of ||dW_i||_F^2\n")
        print(spectra_table(spectra) + "\n")
        if args.spectra_figure:
            title = f"{arch['env']}, {method}, step {backbone.get('global_step', '?')}: singular values of dW_i"
            print(f"wrote {plot_spectra(spectra, title, args.spectra_figure)}\n")

    kept = kept_ranks(actor)
    if kept:
        print("## Ranks kept by --lora-target-rank (the SVD form's unmasked singular values)\n")
        print(kept_rank_table(kept) + "\n")

    mode = "greedy" if args.deterministic else "sampled"
    print(f"## Wasserstein distances between agents' action distributions ({args.episodes} episodes, {mode})\n")
    dist = action_distances(actor, arch["env"], args.episodes, args.seed, args.deterministic, args.max_steps)
    print(distance_table(dist))


if __name__ == "__main__":
    main()
