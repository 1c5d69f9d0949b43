"""VLP toolkit command line: `python cli.py COMMAND ...` (also the `vlp` console script).

Each command lives in its own module, imported only when that command runs, so
`cli.py --help` and `cli.py sql` start fast and `train` never imports the LM code.
A command module provides `add_arguments(parser)` and `run(args) -> int | None`.
Errors meant for the user are raised as `data.errors.VLPError`: printed as one
line (`error: ...`) with exit code 2, never a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help). Order is the order `--help` lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("data.synth_cli", "write a synthetic two-city dataset in nuScenes format"),
    "build-tables": ("data.tables_cli", "derive samples/agents/lanes/cameras tables from a nuScenes-format dataroot"),
    "build-prompts": ("pipeline.prompts_cli", "render ALP/SLP prompts from the derived tables"),
    "embed": ("pipeline.embed_cli", "embed the prompts once with a frozen LM into the Parquet cache"),
    "sql": ("pipeline.sql_cli", "run DuckDB SQL over tables, prompts and embeddings (read-only)"),
    "train": ("vlp.train_cli", "train the camera-to-BEV driving model, optionally with ALP/SLP"),
    "evaluate": ("vlp.evaluate_cli", "evaluate a trained run: L2 / collision / BEV IoU"),
    "experiment": ("vlp.experiment_cli", "run one of the paper's experiments over several seeds"),
    "demo": ("vlp.demo_cli", "the main job end to end on synthetic data with the embedded default LM"),
}


def _top_parser() -> argparse.ArgumentParser:
    lines = "\n".join(f"  {name:<14} {help_}" for name, (_, help_) in COMMANDS.items())
    return argparse.ArgumentParser(
        prog="vlp",
        description="VLP: Vision Language Planning toolkit",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        usage="%(prog)s COMMAND [options]  (%(prog)s COMMAND --help for a command's options)",
        epilog="commands:\n" + lines,
    )


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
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
        if e.name == module_name:
            print(f"error: command {name!r} is not available in this version", file=sys.stderr)
            return 2
        raise
    parser = argparse.ArgumentParser(prog=f"vlp {name}", description=help_)
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    from data.errors import VLPError

    try:
        rc = module.run(args)
    except VLPError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `cli.py sql ... | head`: the reader left; not an error of ours
        return _broken_pipe()
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        return _broken_pipe()
    return int(rc or 0)


def _broken_pipe() -> int:
    import os

    # Python flushes stdout again at exit; point it at /dev/null so that flush cannot fail too
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 141  # 128 + SIGPIPE, as a shell reports a command killed by the pipe


if __name__ == "__main__":
    sys.exit(main())
