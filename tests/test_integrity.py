"""Integrity end to end (issue 14): no command uses corrupt data silently, every failure is one line.

One test (or a parametrized family) per probe of docs/reliability.md: damaged shards and
checkpoints (flipped bytes at several offsets, a truncated file) stop `train`, `train --resume`,
`evaluate` and `sql` with one line naming the file and the repair; permission errors (run as the
user `nobody`), an empty annotation table and out-of-range options are one line with exit 2; a
running `sql` query stops on --timeout, Ctrl-C and SIGTERM and leaves no temp folder.
"""
from __future__ import annotations

import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

import cli
from cli_errors import one_error_line
from test_data import build_work

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(dataroot, WORK) of tests/test_data.py with lm 'fake', and RUN: a 2-step tiny run on it."""
    root = tmp_path_factory.mktemp("integrity")
    dataroot, work = build_work(root)
    run = root / "run"
    assert cli.main(["train", "--dataroot", str(dataroot), "--work", str(work), "--lm", "fake", "--preset", "tiny",
                     "--out", str(run), "--max-steps", "2", "--no-progress"]) == 0
    return dataroot, work, run


def copy_work(work: Path, dst: Path) -> Path:
    shutil.copytree(work, dst)
    return dst


def flip(path: Path, offset: int, n: int = 16) -> None:
    """Invert `n` bytes of `path` from `offset` (in place)."""
    b = bytearray(path.read_bytes())
    for i in range(offset, min(offset + n, len(b))):
        b[i] ^= 0xFF
    path.write_bytes(bytes(b))


def column_offset(shard: Path, column: str) -> int:
    """Byte offset of the middle of `column`'s first column chunk in a Parquet file."""
    col = pq.ParquetFile(shard).metadata.row_group(0)
    for i in range(col.num_columns):
        c = col.column(i)
        if c.path_in_schema.split(".")[0] == column:
            start = c.dictionary_page_offset or c.data_page_offset
            return start + c.total_compressed_size // 2
    raise KeyError(column)


def train_args(dataroot, work, out, *extra):
    return ["train", "--dataroot", str(dataroot), "--work", str(work), "--lm", "fake", "--preset", "tiny",
            "--out", str(out), "--max-steps", "1", "--no-progress", *extra]


# ----------------------------------------------------------------------------- embedding shards

def shard_offsets(shard: Path) -> dict:
    size = shard.stat().st_size
    return {"embedding values": column_offset(shard, "embedding"), "text_hash column": column_offset(shard, "text_hash"),
            "header": 0, "a tenth in": size // 10, "middle": size // 2, "footer": size - 24}


@pytest.mark.parametrize("where", ["embedding values", "text_hash column", "header", "a tenth in", "middle", "footer"])
def test_a_shard_with_flipped_bytes_stops_train_and_sql_naming_it_and_the_repair(world, tmp_path, capsys, where):
    dataroot, work, _ = world
    w = copy_work(work, tmp_path / "work")
    shard = w / "embeddings" / "fake" / "part-00000.parquet"
    flip(shard, shard_offsets(shard)[where])
    repair = f"python cli.py embed --work {w} --lm fake --repair"
    assert cli.main(train_args(dataroot, w, tmp_path / "run")) == 2
    one_error_line(capsys, str(shard), "sha256 does not match", repair)
    assert not (tmp_path / "run" / "checkpoints").exists()
    assert cli.main(["sql", "--work", str(w), "SELECT count(*), max(list_max(embedding)) FROM embeddings"]) == 2
    one_error_line(capsys, str(shard), "sha256 does not match", repair)
    assert cli.main(["sql", "--work", str(w), "SELECT count(*) FROM samples"]) == 0  # other views still answer
    capsys.readouterr()


@pytest.mark.parametrize("verify", [True, False])
def test_a_truncated_shard_is_one_line_naming_it(world, tmp_path, capsys, verify):
    """Also with `--no-verify` (which trusts the bytes): the unreadable footer names the shard."""
    dataroot, work, _ = world
    w = copy_work(work, tmp_path / "work")
    shard = w / "embeddings" / "fake" / "part-00000.parquet"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    assert cli.main(train_args(dataroot, w, tmp_path / "run", *([] if verify else ["--no-verify"]))) == 2
    one_error_line(capsys, str(shard), "--repair")
    assert cli.main(["sql", "--work", str(w), "SELECT count(*) FROM embeddings"]) == 2
    one_error_line(capsys, str(shard), "--repair")


def test_sql_sees_bit_rot_after_a_verified_query_at_the_same_size_and_mtime(world, tmp_path, capsys):
    """No memo of verified files (on disk or in this process) lets a changed byte through: a shard and
    a table verified by one query, then changed with their size and mtime restored (os.utime), are
    refused by the next query of the same process."""
    w = copy_work(world[1], tmp_path / "work")
    shard = w / "embeddings" / "fake" / "part-00000.parquet"
    samples = w / "tables" / "samples.parquet"
    assert cli.main(["sql", "--work", str(w), "SELECT count(*) FROM embeddings, samples"]) == 0
    capsys.readouterr()
    for path, query, at in ((shard, "SELECT count(*) FROM embeddings", shard.stat().st_size // 2),
                            (samples, "SELECT count(*) FROM samples", column_offset(samples, "ego_hist_traj"))):
        st = path.stat()
        flip(path, at)
        os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
        assert (path.stat().st_size, path.stat().st_mtime_ns) == (st.st_size, st.st_mtime_ns)
        assert cli.main(["sql", "--work", str(w), query]) == 2
        one_error_line(capsys, str(path), "sha256 does not match")


def test_sql_no_verify_reads_a_damaged_cache_with_a_warning(world, tmp_path, capsys):
    w = copy_work(world[1], tmp_path / "work")
    shard = w / "embeddings" / "fake" / "part-00000.parquet"
    flip(shard, column_offset(shard, "embedding"), n=4)
    assert cli.main(["sql", "--work", str(w), "--no-verify", "SELECT count(*) FROM embeddings"]) == 0
    assert "were not verified (--no-verify)" in capsys.readouterr().err


# ----------------------------------------------------------------------------- checkpoints

@pytest.mark.parametrize("frac", [0.0, 0.25, 0.5, 0.75, 0.999])
def test_a_checkpoint_with_flipped_bytes_stops_resume_and_evaluate(world, tmp_path, capsys, frac):
    dataroot, work, run = world
    r = tmp_path / "run"
    shutil.copytree(run, r)
    ckpt = r / "checkpoints" / "last.pt"
    flip(ckpt, int(ckpt.stat().st_size * frac), n=64)
    before = ckpt.read_bytes()
    assert cli.main(train_args(dataroot, work, r, "--resume", "--max-steps", "3")) == 2
    one_error_line(capsys, str(ckpt), "python cli.py train")
    assert cli.main(["evaluate", "--run", str(r), "--split", "val", "--plots", "0"]) == 2
    one_error_line(capsys, str(ckpt))
    assert ckpt.read_bytes() == before and not list(r.glob("eval-*.json"))


def test_checkpoints_stay_plain_torch_files_and_a_truncated_one_is_refused(world, tmp_path, capsys):
    import torch

    from vlp.train.train import load_checkpoint

    dataroot, work, run = world
    ckpt = run / "checkpoints" / "last.pt"
    plain = torch.load(ckpt, map_location="cpu", weights_only=False)  # the seal is a zip comment
    assert plain["step"] == load_checkpoint(ckpt)["step"] == 2
    r = tmp_path / "run"
    shutil.copytree(run, r)
    short = r / "checkpoints" / "last.pt"
    short.write_bytes(ckpt.read_bytes()[:-100])
    assert cli.main(["evaluate", "--run", str(r), "--split", "val", "--plots", "0"]) == 2
    one_error_line(capsys, str(short), "no checksum")


# ----------------------------------------------------------------------------- permissions (as a non-root user)

def _nobody():
    import pwd

    try:
        return pwd.getpwnam("nobody")
    except KeyError:
        return None


def as_unprivileged(warm: list[str], probe: list[str]) -> tuple[int, str]:
    """Run `cli.main(probe)` as a non-root user -> (exit code, stderr).

    As root: fork, drop to `nobody` and run in the child. The interpreter's own files may not be
    readable by `nobody` (here it lives under /root), so the child is forked after `cli.main(warm)`
    ran once as root with every module the probe needs already imported."""
    import tempfile

    if os.geteuid() != 0:  # already unprivileged: the permission bits apply as they are
        err = tempfile.TemporaryFile(mode="w+")
        old = os.dup(2)
        os.dup2(err.fileno(), 2)
        try:
            rc = cli.main(probe)
        finally:
            sys.stderr.flush()
            os.dup2(old, 2)
        err.seek(0)
        return rc, err.read()
    user = _nobody()
    if user is None:
        pytest.skip("no user 'nobody' to run the permission probe as")
    assert cli.main(warm) == 0
    err = tempfile.TemporaryFile(mode="w+")
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 99
        try:
            os.dup2(err.fileno(), 2)
            sys.stderr = os.fdopen(2, "w", closefd=False)
            os.setgroups([])
            os.setgid(user.pw_gid)
            os.setuid(user.pw_uid)
            code = int(cli.main(probe))
        except BaseException:  # noqa: BLE001 - a traceback is a failure of the probe
            import traceback

            traceback.print_exc()
        finally:
            sys.stderr.flush()
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    err.seek(0)
    return os.waitstatus_to_exitcode(status), err.read()


def world_readable_copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    for p in [dst, *dst.rglob("*")]:
        p.chmod(0o777 if p.is_dir() else 0o666)
    return dst


@pytest.fixture
def shared_tmp():
    """A folder `nobody` can use (pytest's tmp_path is private to root)."""
    import tempfile

    d = Path(tempfile.mkdtemp(prefix="vlp-integrity-"))
    d.chmod(0o777)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def assert_one_line(rc: int, err: str, *must_contain: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.startswith("error: ")]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, (rc, err)
    for s in must_contain:
        assert s in lines[0], (s, lines[0])


def test_an_unreadable_dataset_file_is_one_line_naming_it(synth_root_noimg, shared_tmp):
    root = world_readable_copy(synth_root_noimg, shared_tmp / "root")
    bad = root / "v1.0-synth" / "sample_data.json"
    bad.chmod(0o000)
    warm = ["build-tables", "--dataroot", str(synth_root_noimg), "--work", str(shared_tmp / "warm"), "--quiet", "--jobs", "1"]
    rc, err = as_unprivileged(warm, ["build-tables", "--dataroot", str(root), "--work", str(shared_tmp / "w"),
                                     "--quiet", "--jobs", "1"])
    assert_one_line(rc, err, str(bad), "permission denied")
    assert not (shared_tmp / "w" / "tables" / "manifest.json").exists()


def test_a_read_only_embeddings_folder_is_one_line_naming_it(world, shared_tmp):
    _, work, _ = world
    w = world_readable_copy(work, shared_tmp / "work")
    (w / "embeddings").chmod(0o555)
    # the warm-up (as root, on another copy) imports what embed needs up to its first write
    warm = ["embed", "--work", str(copy_work(work, shared_tmp / "warm")), "--lm", "minilm", "--limit", "0", "--no-progress"]
    rc, err = as_unprivileged(warm, ["embed", "--work", str(w), "--lm", "minilm", "--no-progress"])
    assert_one_line(rc, err, str(w / "embeddings"), "permission denied")


# ----------------------------------------------------------------------------- tables, options

def test_an_empty_annotation_table_is_valid_all_the_way_through(synth_root, tmp_path, capsys):
    """nuScenes' v1.0-test has no annotations: tables, prompts, training and evaluation all run (with a warning)."""
    from data.tables import load_table
    from test_data import write_cache

    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    (root / "v1.0-synth" / "sample_annotation.json").write_text("[]")
    work = tmp_path / "work"
    assert cli.main(["build-prompts", "--dataroot", str(root), "--work", str(work), "--quiet"]) == 0
    assert "holds no annotations: the agents table is empty" in capsys.readouterr().err
    assert load_table(work, "agents").num_rows == 0 and load_table(work, "samples").num_rows > 0
    prompts = pq.read_table(work / "prompts" / "prompts.parquet", columns=["kind", "text"])
    assert "fg" not in set(prompts.column("kind").to_pylist())
    write_cache(work, "fake", prompts.column("text").to_pylist(), 16)
    run = tmp_path / "run"
    assert cli.main(["train", "--dataroot", str(root), "--work", str(work), "--lm", "fake", "--preset", "tiny",
                     "--out", str(run), "--max-steps", "2", "--no-progress"]) == 0
    assert cli.main(["evaluate", "--run", str(run), "--split", "val", "--plots", "0"]) == 0
    result = json.loads((run / "eval-val.json").read_text())
    assert result["n_evaluated"] > 0 and all(0 < v < 100 for v in result["L2"].values())
    assert set(result["col"].values()) == {0.0}  # nothing to collide with


def numeric_options() -> list[tuple[str, str, tuple]]:
    """(command, option, its range) for every numeric option of every command, as cli.main checks it."""
    import importlib

    out = []
    for name, (module, help_) in cli.COMMANDS.items():
        parser = cli.CommandParser(prog=f"vlp {name}")
        mod = importlib.import_module(module)
        mod.add_arguments(parser)
        out += [(name, opt, rng) for opt, rng in cli.check_numeric_options(parser, getattr(mod, "OPTION_RANGES", None)).items()]
    return out


def test_every_numeric_option_has_a_declared_range():
    opts = numeric_options()
    assert ("embed", "--batch-tokens", (1, None, False)) in opts and ("sql", "--timeout", (0.001, None, False)) in opts
    declared = {(name, o) for name, (module, _) in cli.COMMANDS.items()
                for o in getattr(importlib.import_module(module), "OPTION_RANGES", {})}
    assert sorted({o for c, o, _ in opts if (c, o) not in declared} - set(cli.MINIMUM)) == []


def test_an_option_that_sets_a_config_field_takes_the_fields_range():
    from vlp.model.config import RANGES

    ranges = {(c, o): r for c, o, r in numeric_options()}
    assert ranges[("train", "--max-steps")] == RANGES["train.max_steps"] == (0, None, False)  # 0: all epochs
    assert ranges[("experiment", "--max-steps")] == RANGES["train.max_steps"]
    assert ranges[("train", "--history")] == RANGES["model.history"]
    assert ranges[("train", "--batch-size")] == RANGES["train.batch_size"]
    assert ranges[("evaluate", "--batch-size")] == (cli.MINIMUM["--batch-size"], None, False)  # no config field
    parser = cli.CommandParser(prog="vlp train")
    importlib.import_module("vlp.cli.train").add_arguments(parser)
    cli.check_numeric_options(parser, importlib.import_module("vlp.cli.train").OPTION_RANGES)
    assert parser.parse_args(["--out", "r", "--max-steps", "0"]).max_steps == 0  # the config's default, accepted


@pytest.mark.parametrize("command,option,rng", numeric_options())
def test_an_out_of_range_numeric_option_is_one_line_exit_2(command, option, rng, capsys):
    lo, hi, open_lo = rng
    bad = str(lo - 1) if lo >= 1 else "-1"
    with pytest.raises(SystemExit) as e:
        cli.main([command, option, bad])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: vlp {command}: argument {option}"), err
    assert f"must be a number {cli.range_text(lo, hi, open_lo)}" in err


def test_nan_and_words_are_refused_too(capsys):
    for argv in (["sql", "--timeout", "nan", "--work", "w", "SELECT 1"], ["embed", "--work", "w", "--batch-tokens", "lots"]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 2 and capsys.readouterr().err.count("\n") == 1


# ----------------------------------------------------------------------------- sql: stopping, messages

CROSS = "SELECT count(*) FROM range(100000000) a, range(100000000) b WHERE a.range + b.range = 7"


def sql_process(work: Path, tmpdir: Path, *extra) -> subprocess.Popen:
    env = {**os.environ, "TMPDIR": str(tmpdir), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, str(REPO / "cli.py"), "sql", "--work", str(work), "--threads", "1",
                             *extra, CROSS], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # a shell's & ignores it


def wait_running(p: subprocess.Popen, tmpdir: Path, limit: float = 30.0) -> None:
    """Until the query runs: its temp folder exists (made when the views open) and a moment more."""
    t = time.monotonic()
    while not any(tmpdir.iterdir()):
        assert p.poll() is None and time.monotonic() - t < limit, p.communicate()
        time.sleep(0.05)
    time.sleep(0.5)


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_running_query_stops_within_a_second_on_ctrl_c_and_sigterm_leaving_no_temp_files(world, tmp_path, sig, code):
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    p = sql_process(world[1], tmpdir)
    wait_running(p, tmpdir)
    t = time.monotonic()
    p.send_signal(sig)
    _, err = p.communicate(timeout=30)
    # DuckDB stops within ~0.2 s here; the slack is for a busy machine, not for the design
    assert time.monotonic() - t < 1.5 and p.returncode == code, (p.returncode, err)
    assert "Traceback" not in err and list(tmpdir.iterdir()) == []


def test_sql_timeout_stops_a_query_with_one_line(world, tmp_path):
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    t = time.monotonic()
    p = sql_process(world[1], tmpdir, "--timeout", "0.5")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and err.strip().splitlines() == ["error: sql: the query ran past --timeout 0.5 s and was stopped"]
    assert time.monotonic() - t < 20 and list(tmpdir.iterdir()) == []


def test_sql_messages_name_what_was_given(world, tmp_path, capsys):
    work = world[1]
    assert cli.main(["sql", "--work", str(work), "INSTALL httpfs"]) == 2
    one_error_line(capsys, "INSTALL statements are not allowed")
    assert cli.main(["sql", "--work", str(work), "SELECT " + "(" * 1200 + "1" + ")" * 1200]) == 2
    line = one_error_line(capsys, "expression depth")
    assert "SET max_expression_depth" not in line and "SET is not available" in line
    w = copy_work(work, tmp_path / "work")
    lanes = w / "tables" / "lanes.parquet"
    lanes.unlink()
    lanes.symlink_to(lanes)
    assert cli.main(["sql", "--work", str(w), "SELECT 1"]) == 2
    one_error_line(capsys, str(lanes), "symbolic link loop")


# ----------------------------------------------------------------------------- derived tables, prompts, results (issue 22)

@pytest.mark.parametrize("name", ["samples", "lanes", "cameras", "prompts"])
def test_flipped_bytes_in_a_table_or_the_prompts_stop_train_sql_and_build_prompts(world, tmp_path, capsys, name):
    """Each file's sha256 against its manifest (first use in a process) and the Parquet page CRCs
    (every read): 16 flipped bytes in a data page are refused with one line naming the file."""
    dataroot, work, _ = world
    w = copy_work(work, tmp_path / "work")
    path = w / ("prompts" if name == "prompts" else "tables") / f"{name}.parquet"
    col = {"samples": "ego_hist_traj", "lanes": "points", "cameras": "filename", "prompts": "text"}[name]
    flip(path, column_offset(path, col))
    from vlp.core.fileio import forget_verified

    forget_verified()  # as a new process: the copy's files were never hashed here
    assert cli.main(train_args(dataroot, w, tmp_path / "run")) == 2
    one_error_line(capsys, str(path), "sha256 does not match")
    view = name
    assert cli.main(["sql", "--work", str(w), f"SELECT count(*) FROM {view}"]) == 2
    one_error_line(capsys, str(path), "sha256 does not match")
    if name in ("samples", "lanes"):  # the tables build-prompts reads (of these)
        (w / "prompts" / "manifest.json").unlink()  # so that it rebuilds
        assert cli.main(["build-prompts", "--work", str(w), "--quiet"]) == 2
        one_error_line(capsys, str(path), "sha256 does not match", "build-tables")


def test_the_in_process_memo_still_leaves_every_page_crc_checked(world, tmp_path):
    """A table verified once in this process is not hashed again, but each read checks its page CRCs:
    a byte changed later (same size, mtime restored) is still refused by the next read."""
    from data.tables import load_table
    from vlp.core.errors import VLPError

    w = copy_work(world[1], tmp_path / "work")
    t = load_table(w, "samples")
    path = w / "tables" / "samples.parquet"
    st = path.stat()
    c = [c for c in (pq.ParquetFile(path).metadata.row_group(0).column(i) for i in range(t.num_columns))
         if c.path_in_schema.startswith("ego_hist_traj")][0]
    flip(path, (c.dictionary_page_offset or c.data_page_offset) + c.total_compressed_size - 12, 4)  # the last page's values
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    with pytest.raises(VLPError, match=r"samples\.parquet: damaged Parquet file: a page's CRC does not match .*build-tables"):
        load_table(w, "samples")
    assert t.num_rows


def test_a_damaged_results_file_is_refused_by_sql_results(world, tmp_path, capsys):
    from vlp.core.fileio import write_parquet

    w = copy_work(world[1], tmp_path / "work")
    res = tmp_path / "runs" / "r1" / "eval-val.samples.parquet"
    n = 5000
    write_parquet(res, __import__("pyarrow").table({"run": ["r1"] * n, "split": ["val"] * n, "step": list(range(n)),
                                                   "l2": [0.5 + (i % 7) / 10 for i in range(n)]}))
    q = ["sql", "--work", str(w), "--results", str(res.parent.parent), "SELECT count(*), avg(l2) FROM results"]
    assert cli.main(q) == 0
    capsys.readouterr()
    flip(res, column_offset(res, "l2"))
    assert cli.main(q) == 2
    one_error_line(capsys, str(res), "damaged Parquet file", "rerun the evaluation")  # a page's CRC, or its header
    # the opt-out hands the bytes to DuckDB as they are, with a warning (its answer depends on where they changed)
    assert cli.main(q[:-1] + ["--no-verify", q[-1]]) in (0, 2)
    err = capsys.readouterr().err
    assert "were not verified (--no-verify)" in err and "Traceback" not in err
