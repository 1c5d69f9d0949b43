"""The `vlp` console script: runs the checkout's `cli.py`.

The toolkit's wheel installs the package `vlp` only; `data/`, `pipeline/` and `cli.py` belong to
the checkout (the repository's layout, which its users rely on) and are never installed as
top-level names. So the script finds the checkout beside the `vlp` it was installed from (an
editable install: `pip install -e .`, as scripts/setup.sh does), puts it first on `sys.path` and
runs its `cli.py` as `python cli.py` would (a file run, not an import: the CLI sits above this floor). A non-editable install has no checkout beside it: one line says so and what to
run instead (exit 2). Standard library only, so the message costs nothing to reach.
"""
from __future__ import annotations

import runpy
import sys
from pathlib import Path

CHECKOUT_FILES = ("cli.py", "data/__init__.py", "pipeline/__init__.py", "vlp/__init__.py")


def checkout_root() -> Path | None:
    """The checkout this `vlp` package lives in (its parent holds cli.py, data/, pipeline/), or None."""
    root = Path(__file__).resolve().parents[2]
    return root if all((root / f).is_file() for f in CHECKOUT_FILES) else None


def main() -> int:
    root = checkout_root()
    if root is None:
        here = Path(__file__).resolve().parents[1]
        print(f"error: the `vlp` command runs a checkout's cli.py, and the package vlp at {here} is not in one (a "
              f"non-editable install holds the package vlp only; data/, pipeline/ and cli.py stay in the checkout): "
              f"run `python path/to/vlp-toolkit/cli.py ...`, or install the checkout editable: "
              f"pip install -e path/to/vlp-toolkit", file=sys.stderr)
        return 2
    sys.path.insert(0, str(root))
    runpy.run_path(str(root / "cli.py"), run_name="__main__")  # as `python cli.py`: it exits with the command's code
    return 0


if __name__ == "__main__":
    sys.exit(main())
