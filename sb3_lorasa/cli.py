"""How a training script's run ends: the first Ctrl-C saves and stops (`GracefulInterrupt`), a
known error ends it in one line (`run_cli`), and its last line says where to resume (`stop_hint`).
"""

from __future__ import annotations

import signal
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import envs
from sb3_lorasa.checkpoints import RunWriteError, find_checkpoint
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.vec_envs import WorkerDied


def stop_hint(run_dir: Path, script: str) -> str:
    """What a stopped run tells its user last: its last complete checkpoint and how to resume."""
    try:
        folder = find_checkpoint(run_dir)
    except ConfigError:
        return f"stopped before the first checkpoint of {run_dir}: nothing to resume, start the run again"
    return f"the last complete checkpoint is {folder}; resume with: python {script} --resume {run_dir}"


class GracefulInterrupt:
    """Within `with`: the first Ctrl-C sets `requested` (the loop saves and stops at the end of the
    iteration); a second Ctrl-C raises KeyboardInterrupt at once. An error that stops the loop
    leaves with `stop_hint` set (see `run_cli`), when the `with` was given the run folder."""

    def __init__(self, run_dir: Path | None = None, script: str = "") -> None:
        self.run_dir, self.script = run_dir, script

    def __enter__(self) -> GracefulInterrupt:
        self.requested = False
        self.previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)
        print("\nCtrl-C: saving a checkpoint after this iteration (Ctrl-C again to quit at once)", flush=True)

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        signal.signal(signal.SIGINT, self.previous)
        if isinstance(exc, Exception) and self.run_dir is not None:
            exc.stop_hint = stop_hint(self.run_dir, self.script)


def run_cli(main: Callable[[Any], Any], args: Any, one_line: tuple[type[BaseException], ...] = ()) -> None:
    """Run a script's `main(args)` from the command line. `ConfigError`, `RunWriteError`, `WorkerDied`,
    `envs.EnvOutputError` and the `one_line` types end it in one `error:` line; anything else (a user
    env raising, say) with its traceback. Either way the last line says where to resume from."""
    try:
        main(args)
    except (ConfigError, RunWriteError, WorkerDied, envs.EnvOutputError, *one_line) as err:
        hint = getattr(err, "stop_hint", None)
        sys.exit(f"error: {err}" + (f"\n{hint}" if hint else ""))
    except Exception as err:
        traceback.print_exc()
        if hint := getattr(err, "stop_hint", None):
            print(hint, file=sys.stderr)
        sys.exit(1)
