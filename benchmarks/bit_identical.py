"""Bit-identical check of the training scripts before and after a refactor.

    git worktree add /tmp/before HEAD~1                              # the code before the change
    python benchmarks/bit_identical.py run /tmp/before /tmp/out-old  # every case below with its scripts
    python benchmarks/bit_identical.py run . /tmp/out-new
    python benchmarks/bit_identical.py diff /tmp/out-old /tmp/out-new   # exit 1 on any difference
    CASES=mappo-3m-ps,a2po-3m-lora python benchmarks/bit_identical.py run . /tmp/out   # some cases only

Issue 35's refactor was checked with it (11 cases and both --eval-only runs, identical). It takes
about 5 minutes per tree on 2 cores.

Each case runs a script from ROOT (PYTHONPATH=ROOT) into the same runs folder, so that the saved flags
are the same, then moves the folder to OUT. A case is a first run to 800 steps and a --resume to
1600. Compared: the progress CSVs (every column but the wall-clock ones), every value of every
checkpoint's backbone.pt / adapters.pt (tensors with torch.equal), metadata.json (all but git), the
stdout / stderr (timing rows dropped), the set of files.
"""

import csv
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

SCRATCH = Path(tempfile.gettempdir()) / "sb3_lorasa_bit_identical"
RUNS = SCRATCH / "runs"  # the same path for both trees: the saved flags hold it
TINY = ["--num-envs", "4", "--num-steps", "50", "--eval-interval", "400", "--eval-episodes", "1",
        "--save-interval", "1", "--no-progress-bar", "--runs-dir", str(RUNS)]
CASES = {  # name: (script, flags of the first run, resumed?)
    "mappo-3m-ps": ("mappo", ["--env", "3m", "--rank", "0"], True),
    "mappo-3m-lora": ("mappo", ["--env", "3m", "--rank", "8", "--switch-step", "400"], True),
    "mappo-hc-ps": ("mappo", ["--env", "halfcheetah2x3", "--rank", "0"], True),
    "mappo-hc-lora": ("mappo", ["--env", "halfcheetah2x3", "--rank", "8", "--switch-step", "400"], True),
    "mappo-hc-perdim-lora": ("mappo", ["--env", "halfcheetah2x3", "--rank", "4", "--switch-step", "auto",
                                       "--ratio", "per-dim"], True),
    "mappo-3m-seps-lora": ("mappo", ["--env", "3m", "--sharing", "seps", "--rank", "4", "--switch-step", "400"], True),
    "mappo-3m-pretrained": ("mappo", ["--env", "3m", "--rank", "8", "--pretrained", str(RUNS / "mappo-3m-ps")], False),
    "a2po-3m-ps": ("a2po", ["--env", "3m", "--rank", "0"], True),
    "a2po-3m-lora": ("a2po", ["--env", "3m", "--rank", "8", "--switch-step", "400"], True),
    "a2po-hc-ps": ("a2po", ["--env", "halfcheetah2x3", "--rank", "0"], True),
    "a2po-hc-lora": ("a2po", ["--env", "halfcheetah2x3", "--rank", "8", "--switch-step", "400"], True),
}
EVALS = {"mappo-eval": ("mappo", "mappo-3m-lora"), "a2po-eval": ("a2po", "a2po-hc-lora")}
TENSORS = [0]
TIMING = {"charts/SPS", "time/rollout_s", "time/update_s"}


def script(root: Path, algo: str) -> list[str]:
    return [sys.executable, str(root / "algos" / f"{algo}_lora.py")]


def call(root: Path, cmd: list[str], log: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(root), "PYTHONHASHSEED": "0"}
    start = time.time()
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=SCRATCH)
    log.write_text(f"rc {done.returncode}\n--- stdout\n{done.stdout}--- stderr\n{done.stderr}")
    print(f"  {log.name}: rc {done.returncode}, {time.time() - start:.0f} s", flush=True)
    if done.returncode:
        print(done.stderr[-3000:])


def run(root: Path, out: Path) -> None:
    root = root.resolve()
    shutil.rmtree(RUNS, ignore_errors=True)
    RUNS.mkdir(parents=True)
    logs = out / "logs"
    shutil.rmtree(out, ignore_errors=True)
    logs.mkdir(parents=True)
    only = os.environ.get("CASES")
    for name, (algo, flags, resume) in CASES.items():
        if only and name not in only.split(","):
            continue
        call(root, script(root, algo) + flags + TINY + ["--total-timesteps", "800", "--run-name", name],
             logs / f"{name}.first.txt")
        if resume:
            call(root, script(root, algo) + ["--resume", str(RUNS / name), "--total-timesteps", "1600",
                                             "--no-progress-bar"], logs / f"{name}.resume.txt")
    for name, (algo, case) in EVALS.items():
        if (RUNS / case).exists():
            call(root, script(root, algo) + ["--eval-only", "--checkpoint", str(RUNS / case), "--eval-episodes", "2"],
                 logs / f"{name}.txt")
    shutil.move(str(RUNS), str(out / "runs"))


def same(a, b, where: str, problems: list[str]) -> None:
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dtype == b.dtype
                and a.shape == b.shape and torch.equal(a, b)):
            problems.append(f"{where}: tensors differ")
        TENSORS[0] += 1
    elif isinstance(a, dict) and isinstance(b, dict):
        if list(a) != list(b):
            problems.append(f"{where}: keys {list(a)} != {list(b)}")
        for k in a.keys() & b.keys():
            same(a[k], b[k], f"{where}.{k}", problems)
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if type(a) is not type(b) or len(a) != len(b):
            problems.append(f"{where}: {type(a).__name__}[{len(a)}] != {type(b).__name__}[{len(b)}]")
        for i, (x, y) in enumerate(zip(a, b, strict=False)):  # a length mismatch is reported above
            same(x, y, f"{where}[{i}]", problems)
    elif type(a) is not type(b) or a != b:
        problems.append(f"{where}: {a!r} != {b!r}")


def log_lines(text: str) -> list[str]:
    """stdout / stderr with SB3's tables as `key|value` rows, the timing rows and border lines dropped."""
    lines = []
    for line in text.splitlines():
        if re.fullmatch(r"-+", line.strip()):
            continue
        row = re.fullmatch(r"\|\s*(.*?)\s*\|\s*(.*?)\s*\|", line.strip())
        if row:
            if row[1] in {k.split("/")[-1] for k in TIMING}:
                continue
            line = f"{row[1]}|{row[2]}"
        lines.append(line)
    return lines


def diff(old: Path, new: Path) -> int:
    problems: list[str] = []
    counts = {"csv rows": 0, "csv values": 0, "tensors": 0, "checkpoints": 0, "log lines": 0}
    for log in sorted((old / "logs").iterdir()):
        other = new / "logs" / log.name
        if not other.exists():
            problems.append(f"{log.name}: missing in new")
            continue
        a, b = log_lines(log.read_text()), log_lines(other.read_text())
        counts["log lines"] += len(a)
        if a != b:
            padded = zip(a + [""] * len(b), b + [""] * len(a), strict=True)
            bad = next(i for i, (x, y) in enumerate(padded) if x != y)
            problems.append(f"{log.name}: line {bad}: {a[bad:bad + 1]} != {b[bad:bad + 1]}")
    for run_dir in sorted((old / "runs").iterdir()):
        other = new / "runs" / run_dir.name
        files = {p.relative_to(run_dir).as_posix() for p in run_dir.rglob("*") if "tfevents" not in p.name}
        others = {p.relative_to(other).as_posix() for p in other.rglob("*") if "tfevents" not in p.name}
        if files != others:
            problems.append(f"{run_dir.name}: files {sorted(files ^ others)} in one only")
        for name in sorted(f for f in files & others if f.endswith(".csv")):
            with open(run_dir / name) as f:
                a = list(csv.DictReader(f))
            with open(other / name) as f:
                b = list(csv.DictReader(f))
            if len(a) != len(b) or (a and set(a[0]) != set(b[0])):
                problems.append(f"{run_dir.name}/{name}: {len(a)} vs {len(b)} rows or other columns")
                continue
            counts["csv rows"] += len(a)
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                for k in x.keys() - TIMING:
                    counts["csv values"] += 1
                    if x[k] != y[k]:
                        problems.append(f"{run_dir.name}/{name} row {i} {k}: {x[k]} != {y[k]}")
        for name in sorted(f for f in files & others if f.endswith(".json")):
            a, b = (json.loads((d / name).read_text()) for d in (run_dir, other))
            for d in (a, b):
                d.pop("git")
            same(a, b, f"{run_dir.name}/{name}", problems)
        for name in sorted(f for f in files & others if f.endswith(".pt")):
            a, b = (torch.load(d / name, weights_only=True) for d in (run_dir, other))
            for d in (a, b):  # the git commit of the code that wrote it differs by construction
                if isinstance(d.get("metadata"), dict):
                    d["metadata"] = {k: v for k, v in d["metadata"].items() if k != "git"}
            counts["checkpoints"] += 1
            same(a, b, f"{run_dir.name}/{name}", problems)
    counts["tensors"] = TENSORS[0]
    print(", ".join(f"{v} {k}" for k, v in counts.items()))
    print("\n".join(problems) or "identical")
    return 1 if problems else 0


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] not in ("run", "diff"):
        sys.exit("usage: bit_identical.py run ROOT OUT | diff OLD NEW")
    if sys.argv[1] == "run":
        run(Path(sys.argv[2]), Path(sys.argv[3]))
    else:
        sys.exit(diff(Path(sys.argv[2]), Path(sys.argv[3])))
