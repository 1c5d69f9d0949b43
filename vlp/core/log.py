"""Logging and the one progress switch (as HF `datasets`' `utils/logging.py` + `utils/tqdm.py`).

Library code never prints: it logs to `logging.getLogger("vlp.<module>")` and wraps long loops in
`progress(...)`. Importing this module changes no global state (no handler, no environment
variable); the application (`cli.py`) calls `setup_logging()` once, and a host codebase that
imports our core keeps its own logging configuration.

Progress bars:
- on a terminal (stderr is a TTY): a tqdm bar, as before;
- otherwise (CI logs, `nohup`, SLURM output files): no bar, but a throttled log line at most every
  `VLP_PROGRESS_INTERVAL` seconds (default 30) and one at the end (for `leave=False`, a transient
  bar, only when it wrote lines before), so a log stays readable;
- `set_progress(False)` / `VLP_PROGRESS=0` turns both off, `VLP_PROGRESS=1` forces the bar, and
  `auto` (the default) chooses by the TTY test. `disable=True` at a call site (`--no-progress`,
  non-zero ranks) always wins.

The object returned supports the part of tqdm's API the toolkit uses: iteration, `update`,
`set_postfix`, `set_postfix_str`, `write`, `close` and `with`.
"""
from __future__ import annotations

import logging
import os
import sys
import time

from vlp.core.errors import VLPError

_LIBRARY_ROOT = "vlp"
_progress_override: bool | None = None
_FORMAT = "%(message)s"
_VERBOSE_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def get_logger(name: str) -> logging.Logger:
    """The logger for a module: `get_logger(__name__)`. Names outside `vlp.` are put under it
    (`data.tables` -> `vlp.data.tables`) so one `setup_logging` call configures the toolkit."""
    if name != _LIBRARY_ROOT and not name.startswith(_LIBRARY_ROOT + "."):
        name = f"{_LIBRARY_ROOT}.{name}"
    return logging.getLogger(name)


class _StderrHandler(logging.StreamHandler):
    """A StreamHandler on whatever `sys.stderr` is when a record is emitted (as logging's own
    `lastResort`), so a replaced stderr (pytest's capture, a notebook's) still gets the lines."""

    def __init__(self, level=logging.NOTSET):
        logging.Handler.__init__(self, level)

    @property
    def stream(self):
        return sys.stderr


class _CLIFormatter(logging.Formatter):
    """`message` for info and debug, `warning: message` / `error: message` above (the CLI's style)."""

    def format(self, record: logging.LogRecord) -> str:
        msg = super().format(record)
        if record.levelno >= logging.ERROR:
            return f"error: {msg}"
        if record.levelno >= logging.WARNING:
            return f"warning: {msg}"
        return msg


def is_configured() -> bool:
    """Whether `setup_logging` has put its handler on the toolkit's logger."""
    return any(getattr(h, "_vlp_handler", False) for h in logging.getLogger(_LIBRARY_ROOT).handlers)


def ensure_logging() -> None:
    """`setup_logging()` unless it was called already (an earlier `-q` / `-v` stays): for a script
    that calls a command's `run` itself; `cli.main` sets logging up for every command."""
    if not is_configured():
        setup_logging(0)


def setup_logging(verbosity: int = 0, stream=None) -> None:
    """Configure the toolkit's root logger for an application run (idempotent).

    verbosity: -1 warnings only (`-q`), 0 info (default), 1+ debug with time and module (`-v`).
    `VLP_LOG_LEVEL` (a logging level name) overrides it. Lines go to `stream`, by default to
    whatever `sys.stderr` is at the time; warnings read `warning: ...` (debug: time, level, module)."""
    level = {-1: logging.WARNING, 0: logging.INFO}.get(verbosity, logging.DEBUG if verbosity > 0 else logging.WARNING)
    env = os.environ.get("VLP_LOG_LEVEL")
    if env:
        level = logging.getLevelName(env.upper())
        if not isinstance(level, int):
            raise VLPError(f"VLP_LOG_LEVEL={env!r} is not a logging level (DEBUG, INFO, WARNING, ERROR)")
    root = logging.getLogger(_LIBRARY_ROOT)
    root.setLevel(level)
    for h in list(root.handlers):
        if getattr(h, "_vlp_handler", False):
            root.removeHandler(h)
    handler = logging.StreamHandler(stream) if stream is not None else _StderrHandler()
    handler.setFormatter(logging.Formatter(_VERBOSE_FORMAT) if level <= logging.DEBUG else _CLIFormatter(_FORMAT))
    handler._vlp_handler = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.propagate = False


def set_progress(enabled: bool | None) -> None:
    """True: always a bar; False: no bar and no progress lines; None: `VLP_PROGRESS` / TTY test."""
    global _progress_override
    _progress_override = enabled


def progress_mode(stream=None) -> str:
    """'bar', 'log' or 'off' under the current switch, for output going to `stream` (stderr)."""
    if _progress_override is not None:
        return "bar" if _progress_override else "off"
    env = os.environ.get("VLP_PROGRESS", "auto").strip().lower()
    if env in ("0", "false", "off", "no"):
        return "off"
    if env in ("1", "true", "on", "yes"):
        return "bar"
    stream = stream if stream is not None else sys.stderr
    try:
        return "bar" if stream.isatty() else "log"
    except (AttributeError, ValueError):
        return "log"


def _interval() -> float:
    try:
        return max(0.0, float(os.environ.get("VLP_PROGRESS_INTERVAL", "30")))
    except ValueError:
        return 30.0


class _LogProgress:
    """tqdm's interface, reporting through a logger at most every `interval` seconds."""

    def __init__(self, iterable=None, total=None, desc: str = "", unit: str = "it", initial: int = 0,
                 logger: logging.Logger | None = None, interval: float | None = None, enabled: bool = True,
                 leave: bool = True):
        self.iterable = iterable
        if total is None and iterable is not None:
            try:
                total = len(iterable)
            except TypeError:
                total = None
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.enabled = enabled
        self.log = logger or get_logger("progress")
        self.interval = _interval() if interval is None else interval
        self.t0 = self.last = time.monotonic()
        self.postfix = ""
        self.closed = False
        self.leave, self.lines = leave, 0  # leave=False: a final line only if progress lines were written

    def __iter__(self):
        for x in self.iterable:
            yield x
            self.update(1)
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __len__(self):
        return self.total or 0

    def _line(self) -> str:
        el = time.monotonic() - self.t0
        of = f"/{self.total}" if self.total is not None else ""
        pct = f" ({100.0 * self.n / self.total:.0f}%)" if self.total else ""
        post = f" [{self.postfix}]" if self.postfix else ""
        return f"{self.desc}: {self.n}{of} {self.unit}{pct} in {el:.0f} s{post}"

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if self.enabled and now - self.last >= self.interval and not self.closed:
            self.last = now
            self.lines += 1
            self.log.info(self._line())

    def set_postfix(self, ordered_dict=None, refresh: bool = True, **kw) -> None:
        d = dict(ordered_dict or {}, **kw)
        self.postfix = ", ".join(f"{k}={v}" for k, v in d.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = s

    def set_description(self, desc: str = "", refresh: bool = True) -> None:
        self.desc = desc

    def refresh(self) -> None:
        pass

    def write(self, s: str, file=None, end: str = "\n") -> None:
        self.log.info(s)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self.enabled and self.n and (self.leave or self.lines):
                self.log.info(self._line())


def progress(iterable=None, *, total=None, desc: str = "", unit: str = "it", initial: int = 0,
             disable: bool = False, leave: bool = True, logger: logging.Logger | None = None, **tqdm_kw):
    """A progress bar over `iterable` (or a manual one with `total`), following the switch above.
    `disable=True` turns it off whatever the switch says."""
    mode = "off" if disable else progress_mode()
    if mode == "bar":
        from tqdm import tqdm

        tqdm_kw.setdefault("dynamic_ncols", True)
        return tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, leave=leave,
                    file=sys.stderr, **tqdm_kw)
    return _LogProgress(iterable, total=total, desc=desc, unit=unit, initial=initial, logger=logger,
                        enabled=(mode == "log"), leave=leave)
