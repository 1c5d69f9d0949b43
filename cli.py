"""VLP toolkit command line: `python cli.py COMMAND ...` (also the `vlp` console script).

Each command lives in its own module, imported only when that command runs, so
`cli.py --help` and `cli.py sql` start fast and `train` never imports the LM code.
A command module provides `add_arguments(parser)` and `run(args) -> int | None`.
Errors meant for the user are raised as `vlp.core.errors.VLPError`: printed as one
line (`error: ...`) with exit code 2, never a traceback.

Logging: the toolkit logs through `vlp.core.log` (stderr; `vlp.core.log.setup_logging`, called here once
per command); a command's result (tables, SQL output) goes to stdout. `-v/--verbose` (debug, with
time and module) and `-q/--quiet` (warnings only) go before the command (`vlp -q train ...`) or
after it, where the command has no option of that name. Progress: a bar on a terminal,
throttled log lines otherwise (`VLP_PROGRESS=0|1|auto`).
"""
from __future__ import annotations

import argparse
import errno
import importlib
import importlib.util
import sys
from pathlib import Path

from vlp.core.errors import VLPError
from vlp.core.log import setup_logging

# name -> (module, one-line help). Order is the order `--help` lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("data.synth_cli", "write a synthetic two-city dataset in nuScenes format"),
    "build-tables": ("data.tables_cli", "derive samples/agents/lanes/cameras tables from a nuScenes-format dataroot"),
    "build-prompts": ("pipeline.prompts_cli", "render ALP/SLP prompts from the derived tables"),
    "embed": ("pipeline.embed_cli", "embed the prompts once with a frozen LM into the Parquet cache"),
    "sql": ("pipeline.sql_cli", "run DuckDB SQL over tables, prompts and embeddings (read-only)"),
    "export-bank": ("vlp.cli.export", "write one split's text bank as a single .safetensors/.npz file for another codebase"),
    "train": ("vlp.cli.train", "train the camera-to-BEV driving model, optionally with ALP/SLP"),
    "evaluate": ("vlp.cli.evaluate", "evaluate a trained run: L2 / collision / BEV IoU"),
    "experiment": ("vlp.cli.experiment", "run one of the paper's experiments over several seeds"),
    "demo": ("vlp.cli.demo", "the main job end to end on synthetic data with the embedded default LM"),
    "drive": ("vlp.cli.drive", "closed-loop driving in the synthetic world: driving score, route completion, infractions"),
}

# The smallest value of every numeric option that sets no config field (any command): checked as the
# option is parsed, so `embed --batch-tokens -1` is refused at once. An option that sets a config
# field takes the field's range instead: its command module lists it in `OPTION_RANGES` (derived from
# vlp/model/config.py RANGES). A numeric option in neither is an error of the code
# (tests/test_integrity.py checks that every command's numeric options have a range).
MINIMUM: dict[str, float] = {
    "--batch-size": 1, "--batch-tokens": 1, "--commit-every": 1, "--epochs": 1, "--jobs": 1,
    "--limit": 0, "--plots": 0, "--scenes": 1, "--seed": 0,
    "--threads": 1, "--timeout": 0.001, "--dim": 1, "--val-scenes": 0,
    "--ego-centre-x": 0,
    "--routes": 1, "--seconds": 1, "--slack-seconds": 0, "--gif": 0, "--worst": 0,
}


class CommandParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (`error: vlp embed: argument ...`), exit 2."""

    def error(self, message: str):
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def range_text(lo: float, hi: float | None = None, open_lo: bool = False) -> str:
    """`>= 1`, `> 0`, `in [0, 1]`: how an option's range reads in its error message."""
    if hi is not None:
        return f"in [{lo:g}, {hi:g}]"
    return f"{'>' if open_lo else '>='} {lo:g}"


def _ranged(base, lo: float, hi: float | None, open_lo: bool):
    """`base` (int or float) that also refuses values outside the range and non-finite floats."""

    def convert(text: str):
        value = base(text)
        if value != value or value in (float("inf"), float("-inf")) or value < lo or (open_lo and value == lo) \
                or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"must be a number {range_text(lo, hi, open_lo)}, got {text!r}")
        return value

    convert.__name__ = base.__name__  # argparse's "invalid int value" message names the type
    return convert


def check_numeric_options(parser: argparse.ArgumentParser, ranges: dict | None = None) -> dict[str, tuple]:
    """Give every int/float option of `parser` its range check: `ranges[option]` (lowest, highest or
    None, lowest excluded; a command's `OPTION_RANGES`) or `>= MINIMUM[option]`.
    -> {option: its range} for the numeric options."""
    out = {}
    for action in parser._actions:
        if action.type in (int, float) and action.option_strings:
            option = max(action.option_strings, key=len)
            rng = tuple((ranges or {}).get(option) or (MINIMUM.get(option, 0), None, False))
            action.type = _ranged(action.type, *rng)
            out[option] = rng
    return out


_VERBOSITY_FLAGS = {"-v": 1, "--verbose": 1, "-vv": 2, "-q": -1, "--quiet": -1}


def add_verbosity_options(parser: argparse.ArgumentParser) -> None:
    """`-v/--verbose` and `-q/--quiet` (counted) on a command's parser, unless the command defines one
    of those names itself (`build-tables --quiet` keeps its own meaning; `vlp -q build-tables` works)."""
    taken = parser._option_string_actions
    for flags, dest, help_ in ((("-v", "--verbose"), "_verbose", "more log output (debug, with time and module)"),
                               (("-q", "--quiet"), "_quiet", "log warnings and errors only")):
        if not any(f in taken for f in flags):
            parser.add_argument(*flags, dest=dest, action="count", default=0, help=help_)


def _top_parser() -> argparse.ArgumentParser:
    lines = "\n".join(f"  {name:<14} {help_}" for name, (_, help_) in COMMANDS.items())
    return argparse.ArgumentParser(
        prog="vlp",
        description="VLP: Vision Language Planning toolkit",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        usage="%(prog)s [-v | -q] COMMAND [options]  (%(prog)s COMMAND --help for a command's options)",
        epilog="commands:\n" + lines + "\n\n-v/--verbose: debug log lines; -q/--quiet: warnings only (log on stderr, results on stdout)",
    )


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    verbosity = 0
    while argv and argv[0] in _VERBOSITY_FLAGS:
        verbosity += _VERBOSITY_FLAGS[argv.pop(0)]
    if not argv or argv[0] in ("-h", "--help"):
        _top_parser().print_help()
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module_name, help_ = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name is not None and module_name.startswith(e.name):  # the command's own package or module is missing
            print(f"error: {not_this_checkout(module_name) or f'command {name!r} is not available in this version'}",
                  file=sys.stderr)
            return 2
        raise
    parser = CommandParser(prog=f"vlp {name}", description=help_)
    module.add_arguments(parser)
    add_verbosity_options(parser)
    check_numeric_options(parser, getattr(module, "OPTION_RANGES", None))
    args = parser.parse_args(rest)
    verbosity += getattr(args, "_verbose", 0) - getattr(args, "_quiet", 0)

    try:
        setup_logging(max(-1, verbosity))  # to sys.stderr as it is at each write
        rc = module.run(args)
    except VLPError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `cli.py sql ... | head`: the reader left; not an error of ours
        return _broken_pipe()
    except OSError as e:  # permission denied, read-only or full disk, ...: one line naming the file
        if e.filename is None and e.errno not in _OS_ERRORS:
            raise
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        return _broken_pipe()
    return int(rc or 0)


def not_this_checkout(module_name: str) -> str | None:
    """Why `module_name`'s top-level package is not this checkout's (another `data` or `pipeline` first on
    sys.path, e.g. a host repository's, or none importable), or None when it is the checkout's."""
    top = module_name.split(".")[0]
    mine = Path(__file__).resolve().parent / top
    loaded = sys.modules.get(top)
    spec = None if loaded is not None else importlib.util.find_spec(top)
    where = getattr(loaded, "__file__", None) if loaded is not None else (spec.origin if spec is not None else None)
    if where is not None and Path(where).resolve().parent == mine:
        return None
    found = f"the {top!r} package imported from {Path(where).parent}" if where else f"no {top!r} package is importable"
    return (f"{module_name} is this checkout's ({mine}), but {found}: another {top!r} comes first on sys.path (a host "
            f"repository's own {top}/ on PYTHONPATH?); run `python {Path(__file__).resolve()} ...`, or put {mine.parent} "
            f"first on PYTHONPATH")


_OS_ERRORS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.ELOOP, errno.EISDIR}


def os_error_line(e: OSError) -> str:
    """`PermissionError(13, 'Permission denied', '/w/x')` -> '/w/x: permission denied (...)'."""
    import os

    what = e.filename if e.filename is not None else "a file"
    if e.errno in (errno.EACCES, errno.EPERM):
        if e.filename is not None and not os.path.lexists(e.filename):  # creating it failed: the folder
            folder = os.path.dirname(os.path.abspath(e.filename))
            return (f"{what}: cannot be created, permission denied in the folder {folder}; make the folder "
                    f"writable for this user (e.g. `chmod u+w {folder}`) or use a folder you own")
        return (f"{what}: permission denied; make it readable (and writable, where the command writes it) for "
                f"this user (e.g. `chmod u+rw {what}`) or use a copy you own, and run the command again")
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"{what}: no space left on the device; free some and run the command again (it resumes)"
    if e.errno == errno.EROFS:
        return f"{what}: read-only file system; choose a writable folder"
    return f"{what}: {e.strerror or e}"


def _broken_pipe() -> int:
    import os

    # Python flushes stdout again at exit; point it at /dev/null so that flush cannot fail too
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 141  # 128 + SIGPIPE, as a shell reports a command killed by the pipe


if __name__ == "__main__":
    sys.exit(main())
