"""vlp/core/log.py: logging and the one progress switch. Importing it changes nothing; a bar only on a
terminal; to a file or a pipe, a few throttled lines without carriage returns; VLP_PROGRESS=0 and
disable=True silence it; setup_logging is idempotent and follows -q / -v. And the commands whose
loops used to draw tqdm bars into log files (synth, the table reader, embed) now write a handful
of lines when stderr is a file.
"""
from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vlp.core import log as L
from vlp.core.errors import VLPError

REPO = Path(__file__).resolve().parents[1]


class TTY(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def clean(monkeypatch):
    """Each test starts unconfigured (no vlp handler, no override, no VLP_* variables) and ends so."""
    for k in ("VLP_PROGRESS", "VLP_PROGRESS_INTERVAL", "VLP_LOG_LEVEL"):
        monkeypatch.delenv(k, raising=False)
    root = logging.getLogger("vlp")
    saved = (list(root.handlers), root.level, root.propagate)
    root.handlers = [h for h in root.handlers if not getattr(h, "_vlp_handler", False)]
    L.set_progress(None)
    yield
    L.set_progress(None)
    root.handlers, root.level, root.propagate = saved


def test_import_changes_no_handler_and_no_environment():
    code = ("import json, logging, os\n"
            "env, handlers = dict(os.environ), list(logging.getLogger().handlers)\n"
            "import vlp.core.log\n"
            "print(json.dumps({'env': dict(os.environ) == env, 'root': logging.getLogger().handlers == handlers,\n"
            "                  'vlp': logging.getLogger('vlp').handlers, 'level': logging.getLogger('vlp').level}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"env": True, "root": True, "vlp": [], "level": logging.NOTSET}


def test_a_terminal_gets_a_tqdm_bar(monkeypatch):
    from tqdm import tqdm

    tty = TTY()
    monkeypatch.setattr(sys, "stderr", tty)
    bar = L.progress(range(40), desc="work", unit="row")
    assert isinstance(bar, tqdm)
    assert sum(1 for _ in bar) == 40
    assert "\r" in tty.getvalue() and "40/40" in tty.getvalue()


def test_a_file_gets_throttled_lines_and_a_final_one(monkeypatch):
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # not a terminal
    monkeypatch.setenv("VLP_PROGRESS_INTERVAL", "0.1")
    out = io.StringIO()
    L.setup_logging(0, stream=out)
    t0 = time.monotonic()
    with L.progress(total=30, desc="embed x", unit="rows") as bar:
        for _ in range(30):
            time.sleep(0.02)  # >= 0.6 s in all: about 6 lines at one per 0.1 s, not 30
            bar.update(1)
    elapsed = time.monotonic() - t0
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert 3 <= len(lines) <= min(elapsed / 0.1 + 2, 20), (elapsed, lines)
    assert lines[-1].startswith("embed x: 30/30 rows (100%) in ")
    assert all(line.startswith("embed x: ") for line in lines)


def test_a_transient_bar_leaves_nothing_when_it_was_quick(monkeypatch):
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    out = io.StringIO()
    L.setup_logging(0, stream=out)
    assert list(L.progress(range(5), desc="read tables", leave=False)) == [0, 1, 2, 3, 4]
    assert out.getvalue() == ""
    list(L.progress(range(5), desc="kept"))
    assert out.getvalue().startswith("kept: 5/5 it (100%)")


@pytest.mark.parametrize("how", ["env", "set_progress", "disable"])
def test_the_switch_and_disable_silence_it(monkeypatch, how):
    tty = TTY()
    monkeypatch.setattr(sys, "stderr", tty)  # a terminal: it would draw a bar
    monkeypatch.setenv("VLP_PROGRESS_INTERVAL", "0")
    out = io.StringIO()
    L.setup_logging(0, stream=out)
    if how == "env":
        monkeypatch.setenv("VLP_PROGRESS", "0")
    elif how == "set_progress":
        L.set_progress(False)
    else:
        monkeypatch.setenv("VLP_PROGRESS", "1")  # disable=True wins even over a forced bar
    bar = L.progress(range(10), desc="x", disable=(how == "disable"))
    assert list(bar) == list(range(10))
    assert tty.getvalue() == "" and out.getvalue() == ""


def test_vlp_progress_1_forces_the_bar_and_auto_follows_the_stream(monkeypatch):
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert L.progress_mode() == "log"
    monkeypatch.setenv("VLP_PROGRESS", "1")
    assert L.progress_mode() == "bar"
    monkeypatch.setenv("VLP_PROGRESS", "auto")
    assert L.progress_mode(TTY()) == "bar" and L.progress_mode(io.StringIO()) == "log"


def test_setup_logging_is_idempotent_and_follows_quiet_and_verbose(monkeypatch):
    out = io.StringIO()
    log = L.get_logger("pipeline.embed")
    assert log.name == "vlp.pipeline.embed" and L.get_logger("vlp.core.bank").name == "vlp.core.bank"
    L.setup_logging(0, stream=out)
    L.setup_logging(0, stream=out)
    assert sum(getattr(h, "_vlp_handler", False) for h in logging.getLogger("vlp").handlers) == 1
    log.debug("hidden")
    log.info("shown")
    log.warning("careful")
    assert out.getvalue() == "shown\nwarning: careful\n"  # once each, the CLI's style
    quiet = io.StringIO()
    L.setup_logging(-1, stream=quiet)
    log.info("hidden")
    log.warning("careful")
    assert quiet.getvalue() == "warning: careful\n"
    L.ensure_logging()  # a command's run() after `-q`: stays quiet
    log.info("still hidden")
    assert quiet.getvalue() == "warning: careful\n"
    verbose = io.StringIO()
    L.setup_logging(1, stream=verbose)
    log.debug("detail")
    assert verbose.getvalue().rstrip().endswith("DEBUG vlp.pipeline.embed: detail")
    monkeypatch.setenv("VLP_LOG_LEVEL", "error")
    L.setup_logging(0, stream=verbose)
    assert logging.getLogger("vlp").level == logging.ERROR
    monkeypatch.setenv("VLP_LOG_LEVEL", "chatty")
    with pytest.raises(VLPError, match="VLP_LOG_LEVEL='chatty' is not a logging level"):
        L.setup_logging(0)


def test_the_default_handler_writes_to_the_current_stderr(monkeypatch):
    L.ensure_logging()
    later = io.StringIO()
    monkeypatch.setattr(sys, "stderr", later)  # e.g. pytest's capture or a notebook's stream, set afterwards
    L.get_logger("data.synth").info("hello")
    assert later.getvalue() == "hello\n"


# ----------------------------------------------------------------------------- no flood in a log file


def run_to_file(tmp_path, args, env_extra=None, name="stderr.txt"):
    """Run `args` with stderr to a file (not a terminal), as under nohup or SLURM -> its text."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("VLP_PROGRESS")}
    env.update(env_extra or {})
    err = tmp_path / name
    with open(err, "w") as f:
        r = subprocess.run(args, stdout=subprocess.PIPE, stderr=f, text=True, cwd=REPO, env=env, timeout=600)
    text = err.read_text()
    assert r.returncode == 0, text[-2000:]
    return text


def test_synth_and_the_table_reader_write_a_handful_of_lines_to_a_log_file(tmp_path):
    root = tmp_path / "root"
    text = run_to_file(tmp_path, [sys.executable, "cli.py", "synth", "--out", str(root), "--scenes", "3",
                                  "--no-images"])
    assert "\r" not in text and len(text.splitlines()) <= 3, text
    assert "synth scenes: 3/3 scene (100%)" in text
    text = run_to_file(tmp_path, [sys.executable, "-c", "import sys; from data.nuscenes import load; "
                                  "print(len(load(sys.argv[1], progress=True).records))", str(root)], name="read.txt")
    assert "\r" not in text and len(text.splitlines()) <= 2, text


def test_embed_writes_a_handful_of_lines_to_a_log_file(tmp_path):
    from pipeline.lm_loading import save_random_model
    from pipeline.lm_registry import register
    from test_embed_cli import RUNNER, TINY, prompt_rows, write_prompts

    register(TINY)
    weights = save_random_model(TINY, tmp_path / "tiny")
    work = write_prompts(tmp_path / "w", prompt_rows(300))
    text = run_to_file(tmp_path, [sys.executable, "-c", RUNNER, json.dumps(dataclasses.asdict(TINY)), "embed",
                                  "--work", str(work), "--lm", TINY.id, "--weights", str(weights),
                                  "--commit-every", "20", "--batch-tokens", "64"])
    lines = text.splitlines()
    assert "\r" not in text and 2 <= len(lines) <= 5, text  # 15 shards, ~75 batches: not one line each
    assert lines[0].startswith(f"{TINY.id}: 300 new of 300 distinct texts")
    assert lines[-1].startswith(f"embed {TINY.id}: 300/300 rows (100%)")
