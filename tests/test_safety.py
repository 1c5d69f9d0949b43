"""Nothing good is destroyed by a failing command, and every option is bounded (issue 22).

One test (or family) per row of docs/reliability.md "Outputs, rebuilds, locks and bounds": outputs that
are not regular files (a device, a named pipe, a symbolic link, a folder) are refused by the atomic
writer and every `--out`; a rebuild from a corrupt dataroot keeps the old tables committed; destructive
options (`embed --rebuild / --repair`) run only after the checks that can fail; one writer per RUN and
WORK (two processes); bounds for the range options, `--set` tuples and data-fixed sizes, memory
estimates before allocating, `--resume` differences, a malformed config.json and a torn metrics line;
`sql` bounded in threads, memory and time (the output's writing included).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

import cli
from data.io import write_bytes_atomic, write_json_atomic
from data.tables import TablesConfig, build_tables, load_table, read_manifest, tables_status
from pipeline.sql import format_csv, format_json, format_table, max_threads, run_query, run_to_output
from cli_errors import one_error_line
from test_data import build_work
from vlp.core import resources
from vlp.core.contracts import COMMANDS
from vlp.core.errors import VLPError
from vlp.core.fileio import INPUTS_LOCK_NAME, writer_lock
from vlp.model import config as C
from vlp.model.config import DATA_FIXED
from vlp.model.data import OCC_CLASSES
from vlp.train.train import check_step_memory, step_bytes

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_thread")
SYNTH_VERSION = "v1.0-synth"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(dataroot, WORK) of tests/test_data.py (lm 'fake'), and a `random` control cache in it."""
    root = tmp_path_factory.mktemp("safety")
    dataroot, work = build_work(root)
    assert cli.main(["embed", "--work", str(work), "--lm", "random", "--dim", "8", "--no-progress"]) == 0
    return dataroot, work


def run_cli(*argv, env=None, timeout=120, stdout=subprocess.PIPE) -> subprocess.CompletedProcess:
    e = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run([sys.executable, str(REPO / "cli.py"), *map(str, argv)], cwd=REPO, env=e,
                          stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=timeout)


def hostile_outputs(tmp_path: Path) -> dict:
    """name -> a path that exists and is not a regular file (and, for the link, its target)."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    target = tmp_path / "target.txt"
    target.write_text("keep me\n")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    folder = tmp_path / "folder"
    folder.mkdir()
    out = {"named pipe": fifo, "symbolic link": link, "folder": folder, "/dev/full": Path("/dev/full")}
    return {k: v for k, v in out.items() if os.path.lexists(v)}


# ----------------------------------------------------------------------------- outputs


def test_the_atomic_writer_refuses_what_is_not_a_regular_file_and_leaves_it_as_it_was(tmp_path):
    for name, p in hostile_outputs(tmp_path).items():
        before = os.lstat(p)
        with pytest.raises(VLPError, match="not a regular file") as e:
            write_bytes_atomic(p, b"x" * 100)
        assert str(p) in str(e.value) and "\n" not in str(e.value)
        after = os.lstat(p)
        assert (after.st_mode, after.st_ino) == (before.st_mode, before.st_ino), name
    assert (tmp_path / "target.txt").read_text() == "keep me\n"  # the link's target untouched
    assert not any(".tmp-" in q.name for q in tmp_path.iterdir())
    write_json_atomic(tmp_path / "new.json", {"a": 1})  # a new path and a regular file are still written
    write_json_atomic(tmp_path / "new.json", {"a": 2})
    assert json.loads((tmp_path / "new.json").read_text()) == {"a": 2}


def test_sql_out_refuses_a_device_a_pipe_a_link_and_a_folder(world, tmp_path, capsys):
    work = world[1]
    for name, p in hostile_outputs(tmp_path).items():
        assert cli.main(["sql", "--work", str(work), "--format", "csv", "--out", str(p), "SELECT * FROM samples"]) == 2, name
        one_error_line(capsys, str(p), "not a regular file")
    assert Path("/dev/full").is_char_device()
    assert (tmp_path / "target.txt").read_text() == "keep me\n" and (tmp_path / "link.csv").is_symlink()
    assert (tmp_path / "fifo").is_fifo() and (tmp_path / "folder").is_dir()


def test_sql_out_dash_is_stdout_the_explicit_way_to_fill_a_pipe_or_a_device(world, tmp_path):
    work = world[1]
    res = run_cli("sql", "--work", work, "--format", "csv", "--out", "-", "SELECT count(*) AS n FROM samples")
    assert res.returncode == 0 and res.stdout.splitlines() == ['"n"', "12"], res.stderr
    with open(tmp_path / "r.parquet", "wb") as f:  # parquet to stdout, redirected by the shell
        res = run_cli("sql", "--work", work, "--format", "parquet", "--out", "-", "SELECT sample_token FROM samples",
                      stdout=f)
    assert res.returncode == 0 and pq.read_table(tmp_path / "r.parquet").num_rows == 12
    with open("/dev/null", "wb") as f:  # a device the user chose: through the shell, not replaced
        assert run_cli("sql", "--work", work, "--format", "json", "--out", "-", "SELECT 1", stdout=f).returncode == 0
    assert Path("/dev/null").is_char_device()


def test_export_bank_out_refuses_them_before_loading_the_bank(world, tmp_path, capsys):
    work = world[1]
    for name, p in hostile_outputs(tmp_path).items():
        assert cli.main(["export-bank", "--work", str(work), "--lm", "fake", "--out", str(p)]) == 2, name
        one_error_line(capsys, str(p), "not a regular file")
    assert (tmp_path / "target.txt").read_text() == "keep me\n"
    assert cli.main(["export-bank", "--work", str(work), "--lm", "fake", "--out", str(tmp_path / "b.npz")]) == 0


@pytest.mark.parametrize("command", ["train", "evaluate", "synth", "experiment"])
def test_folder_outputs_refuse_an_empty_path_and_a_file(world, tmp_path, capsys, command):
    dataroot, work = world
    a_file = tmp_path / "a-file"
    a_file.write_text("precious\n")
    base = {"train": ["train", "--dataroot", str(dataroot), "--work", str(work), "--lm", "fake", "--preset", "tiny",
                      "--max-steps", "1", "--no-progress"],
            "evaluate": ["evaluate", "--work", str(work), "--baseline", "const-vel", "--split", "val"],
            "synth": ["synth", "--scenes", "1", "--no-images"],
            "experiment": ["experiment", "planning", "--dataroot", str(dataroot), "--work", str(work)]}[command]
    for out, says in (("", "an empty path"), (str(a_file), "exists and is a file")):
        assert cli.main([*base, "--out", out]) == 2
        one_error_line(capsys, "--out", says)
    assert a_file.read_text() == "precious\n" and sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]
    assert not (REPO / "config.json").exists() and not (REPO / "checkpoints").exists()


# ----------------------------------------------------------------------------- a rebuild keeps the old tables


def test_a_rebuild_from_a_corrupt_dataroot_keeps_the_old_tables_committed(synth_root_noimg, tmp_path, capsys):
    root = tmp_path / "d"
    shutil.copytree(synth_root_noimg, root)
    work = tmp_path / "w"
    assert cli.main(["build-tables", "--dataroot", str(root), "--work", str(work), "--quiet"]) == 0
    before = read_manifest(work)
    rows = load_table(work, "samples").num_rows
    bad = root / SYNTH_VERSION / "sample_data.json"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])  # truncated: not JSON
    capsys.readouterr()
    assert cli.main(["build-tables", "--dataroot", str(root), "--work", str(work), "--quiet", "--force"]) == 2
    one_error_line(capsys, "sample_data.json")
    assert read_manifest(work) == before  # still committed, the same commit
    assert load_table(work, "samples").num_rows == rows
    assert sorted(p.name for p in (work / "tables").iterdir()) == sorted(
        ["manifest.json", "samples.parquet", "agents.parquet", "lanes.parquet", "cameras.parquet"])  # no staging left
    assert cli.main(["sql", "--work", str(work), "SELECT count(*) FROM agents"]) == 0
    # the unchanged dataset: the old tables are those of the dataroot as it was
    shutil.rmtree(root)
    shutil.copytree(synth_root_noimg, root)
    assert tables_status(root, None, work)[0]


def test_a_build_left_by_a_kill_is_cleaned_by_the_next_one(synth_root_noimg, tmp_path):
    work = tmp_path / "w"
    stale = work / "tables" / ".build-999999"
    stale.mkdir(parents=True)
    (stale / "samples.parquet").write_bytes(b"half")
    build_tables(synth_root_noimg, None, work, progress=False)
    assert not stale.exists() and (work / "tables" / "manifest.json").is_file()


# ----------------------------------------------------------------------------- destructive options last


def _cache_files(work: Path, lm: str) -> dict:
    d = work / "embeddings" / lm
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file() and not p.name.startswith(".")}


@pytest.mark.parametrize("extra,says", [
    (["--rebuild", "--device", "cuda"], "--device cuda"),
    (["--rebuild", "--dtype", "fp16"], "--dtype fp16 needs --device cuda"),
    (["--rebuild", "--device", "tpu"], "--device 'tpu': expected cpu, cuda or cuda:N"),
    (["--repair", "--device", "cuda:7"], "--device cuda:7"),
    (["--rebuild", "--dim", "50000000"], "needs about"),
])
def test_rebuild_and_repair_are_refused_before_the_cache_is_touched(world, capsys, extra, says):
    import torch

    if ("cuda" in extra and torch.cuda.is_available()) or ("cuda:7" in extra and torch.cuda.device_count() > 7):
        pytest.skip("this machine has the CUDA device")
    work = world[1]
    dim = [] if "--dim" in extra else ["--dim", "8"]
    before = _cache_files(work, "random")
    assert cli.main(["embed", "--work", str(work), "--lm", "random", *dim, *extra, "--no-progress"]) == 2
    one_error_line(capsys, says)
    assert _cache_files(work, "random") == before  # nothing deleted, nothing rewritten


def test_a_dimension_that_cannot_fit_is_refused_before_allocating(world, capsys):
    import resource

    t = time.perf_counter()
    assert cli.main(["embed", "--work", str(world[1]), "--lm", "random", "--dim", "50000000", "--no-progress"]) == 2
    one_error_line(capsys, "--lm random", "50,000,000 dims per commit needs about", "refused before allocating",
                   "lower --dim")
    assert time.perf_counter() - t < 30
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss < 8 << 20  # KiB: no terabyte was touched


# ----------------------------------------------------------------------------- one writer


def test_the_writer_lock_names_the_holder_and_dies_with_it(tmp_path):
    folder = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; sys.path.insert(0, sys.argv[1]); from vlp.core.fileio import writer_lock\n"
        "with writer_lock(sys.argv[2], 'RUN'):\n    print('held', flush=True); time.sleep(60)"), str(REPO), str(folder)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(VLPError, match=f"RUN {folder} is being written by pid {holder.pid}"):
            with writer_lock(folder, "RUN"):
                pass
    finally:
        holder.kill()  # kill -9: the kernel drops the lock
        holder.wait()
    with writer_lock(folder, "RUN"):
        with writer_lock(folder, "RUN"):  # re-entrant in one process
            pass


def test_a_waiting_lock_says_whom_it_waits_for_and_gets_the_lock_when_the_holder_ends(tmp_path):
    """The experiment runner's inputs lock (two experiments on one WORK): the second waits, it is not refused."""
    folder = tmp_path / "work"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; sys.path.insert(0, sys.argv[1]); from vlp.core.fileio import writer_lock, INPUTS_LOCK_NAME\n"
        "with writer_lock(sys.argv[2], 'WORK', name=INPUTS_LOCK_NAME):\n    print('held', flush=True); sys.stdin.readline(); "
        "time.sleep(0.5)\nprint('released', flush=True)"),
        str(REPO), str(folder)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    said = []
    try:
        assert holder.stdout.readline().strip() == "held"
        with writer_lock(folder, "WORK"):  # the WORK's writer lock is another file: not held
            pass
        with pytest.raises(VLPError, match=f"WORK {folder} is being written by pid {holder.pid}"):
            with writer_lock(folder, "WORK", name=INPUTS_LOCK_NAME):  # without `wait`: refused
                pass

        def release(msg):  # called before the wait blocks: let the holder end, as another experiment would
            said.extend([msg, time.monotonic()])
            holder.stdin.write("done\n")
            holder.stdin.flush()

        with writer_lock(folder, "WORK", name=INPUTS_LOCK_NAME, wait=release) as lock:
            waited = time.monotonic() - said[1]
            assert waited >= 0.4  # it blocked until the holder let go (0.5 s after being told to)
            assert holder.stdout.readline().strip() == "released"
            assert holder.wait(timeout=60) == 0
            assert lock.name == INPUTS_LOCK_NAME
            assert lock.read_text().split()[0] == str(os.getpid())
    finally:
        holder.kill()
        holder.wait()
    assert len(said) == 2 and said[0].startswith(f"waiting for WORK {folder}: held by pid {holder.pid}")


def test_two_trains_into_the_same_run_the_second_refuses(world, tmp_path):
    dataroot, work = world
    run = tmp_path / "run"
    args = ["train", "--dataroot", dataroot, "--work", work, "--lm", "fake", "--preset", "tiny", "--out", run,
            "--no-progress", "--set", "train.tensorboard=false"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    first = subprocess.Popen([sys.executable, str(REPO / "cli.py"), *map(str, args), "--max-steps", "400",
                              "--epochs", "100"], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        t = time.monotonic()
        while not (run / "metrics.jsonl").exists():  # the first is training
            assert first.poll() is None and time.monotonic() - t < 120, first.communicate()
            time.sleep(0.1)
        second = run_cli(*args, "--max-steps", "1")
        assert first.poll() is None
        assert second.returncode == 2, second.stderr
        assert second.stderr.strip().splitlines() == [
            f"error: RUN {run} is being written by pid {first.pid} ({' '.join([str(REPO / 'cli.py'), *map(str, args)])}"
            f" --max-steps 400 --epochs 100); wait for it to finish (or stop it); or train into another --out"]
        second = run_cli(*args, "--max-steps", "1", "--resume")
        assert second.returncode == 2 and "is being written by pid" in second.stderr
    finally:
        first.kill()
        first.communicate()
    steps = [json.loads(ln)["step"] for ln in (run / "metrics.jsonl").read_text().splitlines() if ln.strip()]
    assert steps == sorted(set(steps))  # one writer: no interleaved rows


def test_two_builds_of_the_same_work_the_second_refuses(synth_root_noimg, tmp_path):
    work = tmp_path / "w"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; sys.path.insert(0, sys.argv[1]); from vlp.core.fileio import writer_lock\n"
        "with writer_lock(sys.argv[2], 'WORK'):\n    print('held', flush=True); time.sleep(60)"), str(REPO), str(work)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(VLPError, match=f"WORK {work} is being written by pid {holder.pid}"):
            build_tables(synth_root_noimg, None, work, progress=False)
        res = run_cli("build-prompts", "--dataroot", synth_root_noimg, "--work", work, "--quiet")
        assert res.returncode == 2 and f"is being written by pid {holder.pid}" in res.stderr
    finally:
        holder.kill()
        holder.wait()
    assert not (work / "tables" / "manifest.json").exists()
    with writer_lock(work, "WORK"):  # build-prompts runs build-tables under the same lock
        build_tables(synth_root_noimg, None, work, progress=False)


# ----------------------------------------------------------------------------- bounds


@pytest.mark.parametrize("command", ["build-tables", "build-prompts"])
@pytest.mark.parametrize("value", ["-inf,inf", "nan,3", "0,inf", "30,-30", "5,5"])
def test_range_options_must_be_finite_and_increasing(synth_root_noimg, tmp_path, capsys, command, value):
    assert cli.main([command, "--dataroot", str(synth_root_noimg), "--work", str(tmp_path / "w"),
                     f"--x-range={value}"]) == 2
    one_error_line(capsys, "--x-range", "finite, increasing")
    assert not (tmp_path / "w" / "tables").exists()


def test_the_data_fixed_sizes_match_their_sources():
    assert DATA_FIXED["num_classes"][0] == len(OCC_CLASSES)
    assert DATA_FIXED["num_commands"][0] == len(COMMANDS)
    assert DATA_FIXED["fut_steps"][0] == TablesConfig().fut_steps


@pytest.mark.parametrize("item,says", [
    ("model.backbone_channels=[]", "model.backbone_channels: expected a non-empty list of positive integers"),
    ("model.backbone_channels=[16,0,32]", "model.backbone_channels: expected a non-empty list of positive integers"),
    ("model.backbone_channels=[16,-8]", "model.backbone_channels: expected a non-empty list of positive integers"),
    ("model.backbone_channels=[16.5,32]", "model.backbone_channels: expected a list of integers"),
    ("model.z_range=[1]", "model.z_range: expected two finite, increasing numbers"),
    ("model.z_range=[]", "model.z_range: expected two finite, increasing numbers"),
    ("model.z_range=[4,-4]", "model.z_range: expected two finite, increasing numbers"),
    ("model.x_range=[30,-30]", "model.x_range: expected two finite, increasing numbers"),
    ("model.x_range=[-30,0,30]", "model.x_range: expected two finite, increasing numbers"),
    ("model.y_range=[-Infinity,Infinity]", "model.y_range: expected finite numbers"),
    ("model.num_classes=7", "model.num_classes: must be 5"),
    ("model.num_classes=0", "model.num_classes: must be >= 1"),
    ("model.fut_steps=4", "model.fut_steps: must be 6"),
    ("model.num_commands=2", "model.num_commands: must be 3"),
    ("model.image_h=1", "model.image_h: at least 16 pixels"),
    ("model.image_w=1", "model.image_w: at least 16 pixels"),
    ("model.history=100000", "model.history: at most 40"),
    ("train.device=tpu", "train.device: 'tpu' is not one of cpu, cuda"),
])
def test_set_values_are_bounded_in_config_validation(world, tmp_path, capsys, item, says):
    with pytest.raises(VLPError, match="^--set: config " + says.replace("[", r"\[").replace("(", r"\(")):
        C.build("tiny", set_items=[item])
    dataroot, work = world  # and from the command line: one line, exit 2, nothing written
    assert cli.main(["train", "--dataroot", str(dataroot), "--work", str(work), "--lm", "fake", "--preset", "tiny",
                     "--out", str(tmp_path / "run"), "--max-steps", "1", "--no-progress", "--set", item]) == 2
    one_error_line(capsys, says)
    assert not (tmp_path / "run").exists()


def test_history_and_device_options_are_bounded(world, tmp_path, capsys):
    dataroot, work = world
    base = ["train", "--dataroot", str(dataroot), "--work", str(work), "--lm", "fake", "--preset", "tiny",
            "--out", str(tmp_path / "run"), "--max-steps", "1", "--no-progress"]
    assert cli.main([*base, "--history", "1000000"]) == 2
    one_error_line(capsys, "model.history: at most 40")
    with pytest.raises(SystemExit) as e:
        cli.main([*base, "--device", "tpu"])
    assert e.value.code == 2
    one_error_line(capsys, "--device", "invalid choice: 'tpu'")
    assert not (tmp_path / "run").exists()


def test_a_step_that_cannot_fit_in_memory_is_refused_before_allocating(monkeypatch):
    cfg = C.build("tiny", set_items=["model.history=40"])
    check_step_memory(cfg)  # fits here
    monkeypatch.setattr(resources, "available_memory", lambda: step_bytes(cfg) // 2)
    with pytest.raises(VLPError, match=r"a training step \(batch 2 x \(model.history 40 \+ 1\) frames.* needs about "
                                       r".*lower --history"):
        check_step_memory(cfg)
    small = C.build("tiny")
    assert step_bytes(small) < step_bytes(cfg) // 20  # the history frames are most of it


# ----------------------------------------------------------------------------- resume


@pytest.fixture(scope="module")
def a_run(world, tmp_path_factory):
    dataroot, work = world
    run = tmp_path_factory.mktemp("runs") / "run"
    base = ["train", "--dataroot", str(dataroot), "--work", str(work), "--lm", "fake", "--preset", "tiny",
            "--out", str(run), "--no-progress", "--set", "train.tensorboard=false"]
    assert cli.main([*base, "--max-steps", "2"]) == 0
    return base, run


def copy_run(a_run, tmp_path) -> tuple[list, Path]:
    base, run = a_run
    dst = tmp_path / "run"
    shutil.copytree(run, dst)
    return [str(dst) if a == str(run) else a for a in base], dst


def test_resume_with_a_different_set_names_the_keys_that_differ(a_run, tmp_path, capsys):
    base, run = copy_run(a_run, tmp_path)
    assert cli.main([*base, "--resume", "--max-steps", "3", "--set", "model.bev_channels=64",
                     "--set", "train.lr=0.1"]) == 2
    one_error_line(capsys, "--resume continues", "model.bev_channels (the run has 32, given 64)",
                   "train.lr (the run has 0.0002, given 0.1)")
    assert cli.main([*base, "--resume", "--max-steps", "3", "--set", "train.threads=1",
                     "--set", "model.bev_channels=32"]) == 0  # free keys, and the run's own value


def test_a_malformed_run_config_on_resume_is_one_line(a_run, tmp_path, capsys):
    base, run = copy_run(a_run, tmp_path)
    cfg = run / "config.json"
    good = cfg.read_text()
    for bad, says in ((good[: len(good) // 2], "not valid JSON"), ("[1, 2]", "expected a JSON object"),
                      ('{"model": 3}', "must be an object"), ('{"model": {"bev_h": "wide"}}', "model.bev_h"),
                      (b"\xff\xfe".decode("latin-1"), "not valid JSON")):
        cfg.write_text(bad)
        assert cli.main([*base, "--resume", "--max-steps", "3"]) == 2
        one_error_line(capsys, str(cfg), says)


def test_a_torn_last_metrics_line_is_dropped_on_resume_with_a_warning(a_run, tmp_path, capsys):
    base, run = copy_run(a_run, tmp_path)
    metrics = run / "metrics.jsonl"
    rows = metrics.read_text()
    metrics.write_text(rows + '{"step": 3, "epoch": 1, "lr": 0.00')  # a crash while step 3 was written
    capsys.readouterr()
    assert cli.main([*base, "--resume", "--max-steps", "3"]) == 0
    err = capsys.readouterr().err
    assert f"{metrics}: line 3 is torn" in err and "dropped it" in err
    assert [json.loads(ln)["step"] for ln in metrics.read_text().splitlines()] == [1, 2, 3]
    # damage before the end is not a torn line: refused, naming the line
    lines = metrics.read_text().splitlines()
    metrics.write_text("\n".join([lines[0], "{oops", *lines[1:]]) + "\n")
    assert cli.main([*base, "--resume", "--max-steps", "4"]) == 2
    one_error_line(capsys, f"{metrics}: line 2 is not a JSON row")


# ----------------------------------------------------------------------------- sql bounds


def test_sql_threads_have_a_maximum(world, capsys):
    assert max_threads() == (os.cpu_count() or 1) * 4
    assert cli.main(["sql", "--work", str(world[1]), "--threads", "100000", "SELECT count(*) FROM samples"]) == 2
    one_error_line(capsys, "--threads 100000", f"[1, {max_threads()}]")
    assert cli.main(["sql", "--work", str(world[1]), "--threads", str(max_threads()), "SELECT 1"]) == 0


def test_sql_sets_a_memory_limit(world, capsys):
    got = run_query(world[1], "SELECT current_setting('memory_limit') AS m", memory_limit="1GiB").column("m")[0].as_py()
    assert got == "1.0 GiB"
    def setting(**kw):
        return run_query(world[1], "SELECT current_setting('memory_limit') AS m", **kw).column("m")[0].as_py()

    assert setting() == setting(memory_limit="50%") != setting(memory_limit=None)  # ours: half, DuckDB's: 80 %
    for bad in ("lots", "0GB", "150%", "-1GB"):
        assert cli.main(["sql", "--work", str(world[1]), f"--memory-limit={bad}", "SELECT 1"]) == 2
        one_error_line(capsys, "--memory-limit")


BIG = "SELECT range AS x, repeat('a', 100) AS s FROM range(200000000)"


@pytest.mark.parametrize("fmt", ["csv", "json", "parquet"])
def test_sql_timeout_covers_writing_the_output(world, tmp_path, fmt):
    out = tmp_path / "out" / f"big.{fmt}"
    out.parent.mkdir()
    t = time.monotonic()
    res = run_cli("sql", "--work", world[1], "--threads", "1", "--format", fmt, "--out", out, "--timeout", "1.5", BIG)
    took = time.monotonic() - t
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines() == ["error: sql: the query ran past --timeout 1.5 s and was stopped"]
    assert took < 20 and list(out.parent.iterdir()) == []  # no output, no temp file


def test_sql_streamed_output_is_the_same_as_the_whole_table(world, tmp_path):
    work = world[1]
    q = "SELECT * FROM samples ORDER BY sample_token"
    table = run_query(work, q)
    for fmt, whole in (("csv", format_csv(table)), ("json", format_json(table).encode()),
                       ("table", format_table(table).encode())):
        assert run_to_output(work, q, fmt, out=tmp_path / f"o.{fmt}") == table.num_rows
        assert (tmp_path / f"o.{fmt}").read_bytes() == whole, fmt
    run_to_output(work, q, "parquet", out=tmp_path / "o.parquet")
    assert pq.read_table(tmp_path / "o.parquet").equals(table)
    empty = run_query(work, q + " LIMIT 0")
    assert run_to_output(work, q + " LIMIT 0", "csv", out=tmp_path / "e.csv") == 0
    assert (tmp_path / "e.csv").read_bytes() == format_csv(empty)
    run_to_output(work, q + " LIMIT 0", "json", out=tmp_path / "e.json")
    assert (tmp_path / "e.json").read_text() == "[]\n"
