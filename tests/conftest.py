"""Fixtures shared by test files."""

from pathlib import Path

import pytest
from _scripts import reproduce_cli


@pytest.fixture(scope="session")
def smoke_grid(tmp_path_factory) -> tuple[Path, Path]:
    """`reproduce.py --grid smoke` run once with the local launcher: `(runs dir, out dir)`. The Slurm
    tests compare their grid with this one."""
    pytest.importorskip("matplotlib")
    pytest.importorskip("submitit")
    root = tmp_path_factory.mktemp("smoke")
    runs, out = root / "runs", root / "out"
    done = reproduce_cli("--grid", "smoke", "--runs-dir", str(runs), "--out", str(out), "--policy-episodes", "1",
                         timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return runs, out
