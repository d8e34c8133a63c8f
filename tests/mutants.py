"""Break the layers in one place at a time and run the equivalence tests: each mutant must fail some.

    python tests/mutants.py      # about a minute on 2 cores (7 mutants, each caught)

Shows that the tolerances of tests/_tolerance.py still catch real errors, down to an adapter off by
one part in 1e9 (the float64 tests). Each mutant edits sb3_lorasa/lora.py and restores it, also on
Ctrl-C; run it on a clean tree. Not part of the suite (its name does not start with test_).
"""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
LORA = ROOT / "sb3_lorasa" / "lora.py"
MERGED = "return torch.baddbmm(base, lora_B, lora_A, alpha=self.scaling)  # W[g(i)] + s B_i A_i"
GROUPS = "base = self.weight[self.group_of_agent if agents is None else self.group_of_agent[agents]]"
MERGE = "            weight = layer.agent_weight().clone()\n"
MUTANTS = {  # name: (the line of lora.py, what it becomes)
    "drop agent 0's adapter in the batched weight": (
        MERGED, "return torch.baddbmm(base, torch.cat([0 * lora_B[:1], lora_B[1:]]), lora_A, alpha=self.scaling)"),
    "adapter scaled by (1 + 1e-9)": (
        MERGED, "return torch.baddbmm(base, lora_B, lora_A, alpha=self.scaling * (1 + 1e-9))"),
    "merge drops the last agent's delta": (
        MERGE, MERGE + "            weight[-1] = weight[-1] - layer.delta_weight()[-1]\n"),
    "subset forward uses the first agents' adapters": (
        "else (self.lora_A[agents], self.lora_B[agents])",
        "else (self.lora_A[: len(agents)], self.lora_B[: len(agents)])"),
    "group table ignored for grouped layers": (
        GROUPS, GROUPS.replace("[self.group_of_agent if", "[0 * self.group_of_agent if")),
    "GRU reset by 0.999 instead of 0": (
        "keep = 1.0 - episode_starts.to(x.dtype)", "keep = 1.0 - 0.999 * episode_starts.to(x.dtype)"),
    "GRU hidden carries 1e-9 of error": ("steps_keep = None\n", "steps_keep = None\n        h0 = h0 * (1 + 1e-9)\n"),
}
TESTS = ["tests/test_lora.py", "tests/test_fast_paths.py", "tests/test_phase2.py", "tests/test_gaussian_head.py",
         "tests/test_transfer.py::test_a_ps_actor_runs_on_more_agents_with_the_same_weights"]


def main() -> None:
    survivors = []
    for name, (old, new) in MUTANTS.items():
        text = LORA.read_text()
        if text.count(old) != 1:
            sys.exit(f"error: mutant {name!r}: its line is not (once) in {LORA}")
        LORA.write_text(text.replace(old, new))
        try:
            out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *TESTS], cwd=ROOT,
                                 capture_output=True, text=True).stdout
        finally:
            LORA.write_text(text)
        failed = sorted({line.split(" ")[1].split("[")[0] for line in out.splitlines() if line.startswith("FAILED")})
        print(f"## {name}: {out.strip().splitlines()[-1]}")
        for test in failed:
            print("   ", test)
        if not failed:
            survivors.append(name)
    sys.exit(f"mutants no test caught: {survivors}" if survivors else 0)


if __name__ == "__main__":
    main()
