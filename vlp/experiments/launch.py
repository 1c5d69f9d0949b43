"""Running our own CLI as a child process (`experiment`'s runs, `demo`'s stages): by module, not by a
path into the checkout, and with the same source tree first on the child's path as this process's."""
from __future__ import annotations

import os
import sys
from pathlib import Path

CLI_MODULE = "cli"  # the entry point's module (`python -m cli`; the `vlp` console script runs the same cli.py)
SOURCE_ROOT = Path(__file__).resolve().parents[2]  # the folder that holds our packages (vlp/, data/, pipeline/)


def cli_argv(argv: list[str]) -> list[str]:
    """The child's command line for `vlp ARGV...`: this interpreter, `-m cli`."""
    return [sys.executable, "-m", CLI_MODULE, *argv]


def cli_env(env: dict | None = None) -> dict:
    """`env` (default: this process's environment) with our source tree first on PYTHONPATH, so the
    child imports the same `cli`, `vlp`, `data` and `pipeline` as this process, from any working folder."""
    env = dict(os.environ if env is None else env)
    rest = env.get("PYTHONPATH", "")
    env["PYTHONPATH"] = str(SOURCE_ROOT) + (os.pathsep + rest if rest else "")
    return env
