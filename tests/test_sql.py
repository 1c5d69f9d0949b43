"""`cli.py sql`: views over tables, prompts and embeddings; output formats; read-only guarantee."""
from __future__ import annotations

import csv
import hashlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from vlp.core.errors import VLPError
from pipeline import prompts as P
from pipeline import sql as S
from test_prompts import fixture_rows, write_tables, write_two_sample_tables

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def work(tmp_path):
    """Tables for two samples (Singapore, Boston) and their prompts."""
    w = tmp_path / "work"
    write_two_sample_tables(w)
    P.build_prompts(w, P.PromptConfig(), progress=False, log=lambda *a: None)
    return w


def write_embeddings(work: Path, lm: str, hashes, dim: int, dtype, listed=True, extra_unlisted=False):
    """A fake embedding cache in the contract's layout: shard + manifest.json (written last)."""
    d = work / "embeddings" / lm
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(len(lm))
    emb = rng.normal(size=(len(hashes), dim)).astype(dtype)
    emb[0] = 1.0  # a known vector for the similarity query
    t = pa.table({"text_hash": pa.array(hashes, pa.string()),
                  "embedding": pa.FixedSizeListArray.from_arrays(pa.array(emb.reshape(-1)), dim),
                  "n_tokens": pa.array(np.full(len(hashes), 9, np.int32)),
                  "truncated": pa.array(np.zeros(len(hashes), bool))})
    pq.write_table(t, d / "part-00000.parquet")
    if extra_unlisted:  # a shard being written by an interrupted run: not in the manifest
        pq.write_table(t, d / "part-00001.parquet")
    shards = [{"file": "part-00000.parquet", "rows": len(hashes),
                "sha256": hashlib.sha256((d / "part-00000.parquet").read_bytes()).hexdigest()}] if listed else []
    (d / "manifest.json").write_text(json.dumps({"format": 1, "lm": lm, "dim": dim, "rows": len(hashes),
                                                 "dtype": np.dtype(dtype).name, "shards": shards}))
    return emb


def tree_digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def cli(capfd):
    """Run `cli.py sql ARGS` in this process -> (returncode, stdout, stderr)."""
    import cli as entry

    def run(*args):
        rc = entry.main(["sql", *args])
        out, err = capfd.readouterr()
        return subprocess.CompletedProcess(args, rc, out, err)

    return run


# ----------------------------------------------------------------------------- views


def test_all_six_views_exist_and_read_the_work_files(work):
    t = S.run_query(work, "SELECT name FROM (SHOW TABLES) ORDER BY name")
    assert t.column("name").to_pylist() == sorted(S.VIEWS)
    n = S.run_query(work, "SELECT count(*) AS n FROM prompts").column("n")[0].as_py()
    assert n == pq.read_metadata(work / "prompts" / "prompts.parquet").num_rows
    t = S.run_query(work, "SELECT token FROM agents WHERE label = 'car' ORDER BY token")
    assert t.column("token").to_pylist() == ["car1", "car2"]


def test_fixed_size_arrays_keep_their_shapes(work):
    t = S.run_query(work, "SELECT column_name, column_type FROM (DESCRIBE agents)")
    types = dict(zip(t.column(0).to_pylist(), t.column(1).to_pylist()))
    assert types["fut_traj"] == "FLOAT[2][6]" and types["fut_mask"] == "BOOLEAN[6]"
    t = S.run_query(work, "SELECT column_name, column_type FROM (DESCRIBE lanes)")
    assert dict(zip(t.column(0).to_pylist(), t.column(1).to_pylist()))["points"] == "FLOAT[2][]"
    t = S.run_query(work, "SELECT fut_traj[6][1] AS x6, ego_status FROM agents JOIN samples USING (sample_token) "
                          "WHERE token = 'car1'")
    assert t.column("x6")[0].as_py() == pytest.approx(15.94)


def test_an_absent_embedding_cache_is_an_empty_view_with_the_contract_columns(work):
    t = S.run_query(work, "DESCRIBE embeddings")
    cols = dict(zip(t.column("column_name").to_pylist(), t.column("column_type").to_pylist()))
    assert cols == {"text_hash": "VARCHAR", "embedding": "FLOAT[]", "n_tokens": "INTEGER",
                    "truncated": "BOOLEAN", "lm": "VARCHAR"}
    assert S.run_query(work, "SELECT count(*) AS n FROM embeddings").column("n")[0].as_py() == 0


def test_embeddings_view_unions_the_listed_shards_of_every_lm(work):
    hashes = S.run_query(work, "SELECT DISTINCT text_hash FROM prompts ORDER BY 1").column(0).to_pylist()
    write_embeddings(work, "minilm", hashes, 4, np.float16, extra_unlisted=True)
    write_embeddings(work, "clip-rn101", hashes[:5], 3, np.float32)
    write_embeddings(work, "gpt2", hashes, 3, np.float32, listed=False)  # no committed shard yet
    t = S.run_query(work, "SELECT lm, count(*) AS n, min(len(embedding)) AS d FROM embeddings GROUP BY lm ORDER BY lm")
    assert t.to_pylist() == [{"lm": "clip-rn101", "n": 5, "d": 3}, {"lm": "minilm", "n": len(hashes), "d": 4}]
    # nearest prompts by cosine similarity (float16 shards read as FLOAT)
    q = ("WITH e AS (SELECT text_hash, embedding::FLOAT[4] AS v FROM embeddings WHERE lm = 'minilm') "
         "SELECT p.key, array_cosine_similarity(e.v, [1, 1, 1, 1]::FLOAT[4]) AS sim FROM e JOIN prompts p "
         "USING (text_hash) ORDER BY sim DESC, p.key LIMIT 3")
    t = S.run_query(work, q)
    assert t.column("sim")[0].as_py() == pytest.approx(1.0)
    assert S.run_query(work, f"SELECT text_hash FROM prompts WHERE key = '{t.column('key')[0].as_py()}'"
                       ).column(0)[0].as_py() == hashes[0]


def test_a_manifest_listing_a_missing_shard_is_an_error(work):
    write_embeddings(work, "minilm", ["a" * 64], 4, np.float16)
    (work / "embeddings" / "minilm" / "part-00000.parquet").unlink()
    with pytest.raises(VLPError, match=r"lists shard part-00000.parquet"):
        S.run_query(work, "SELECT 1")


# ----------------------------------------------------------------------------- output formats


Q = "SELECT kind, count(*) AS n, max(clip_tokens) AS max_tokens FROM prompts WHERE variant = 'full' GROUP BY kind ORDER BY kind"
WANT = [{"kind": "ego", "n": 4}, {"kind": "fg", "n": 4}, {"kind": "lane", "n": 2}]


def test_table_output_is_aligned_with_a_row_count(work, cli):
    r = cli("--work", str(work), Q)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].split() == ["kind", "n", "max_tokens"]
    assert set(lines[1].replace(" ", "")) == {"-"}
    assert [ln.split()[:2] for ln in lines[2:5]] == [["ego", "4"], ["fg", "4"], ["lane", "2"]]
    assert len({len(ln) for ln in lines[1:5]}) == 1  # numbers right-aligned to the column width
    assert lines[5] == "(3 rows)"


def test_csv_json_and_parquet_outputs_hold_the_same_rows(work, tmp_path, cli):
    r = cli("--work", str(work), Q, "--format", "csv")
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    assert [(d["kind"], int(d["n"])) for d in rows] == [(w["kind"], w["n"]) for w in WANT]
    r = cli("--work", str(work), Q, "--format", "json")
    js = json.loads(r.stdout)
    assert [(d["kind"], d["n"]) for d in js] == [(w["kind"], w["n"]) for w in WANT]
    out = tmp_path / "res.parquet"
    r = cli("--work", str(work), Q, "--format", "parquet", "--out", str(out))
    assert r.returncode == 0, r.stderr
    t = pq.read_table(out)
    assert [(d["kind"], d["n"]) for d in t.to_pylist()] == [(w["kind"], w["n"]) for w in WANT]
    assert [d["max_tokens"] for d in t.to_pylist()] == [d["max_tokens"] for d in js]


def test_nested_values_are_written_as_json_in_csv(work, cli):
    r = cli("--work", str(work), "SELECT token, fut_mask, fut_traj FROM agents WHERE token = 'ped1'", "--format", "csv")
    row = next(csv.DictReader(io.StringIO(r.stdout)))
    assert json.loads(row["fut_mask"]) == [True, True, True, False, False, False]
    assert json.loads(row["fut_traj"])[0] == [4.2, -3.1]  # float32 printed at its own precision


def test_parquet_needs_out(work, cli):
    r = cli("--work", str(work), "SELECT 1", "--format", "parquet")
    assert r.returncode == 2 and "--out" in r.stderr


# ----------------------------------------------------------------------------- read-only guarantee


@pytest.mark.parametrize("stmt", [
    "COPY prompts TO '{w}/tables/samples.parquet' (FORMAT parquet)",
    "COPY (SELECT * FROM agents) TO '{w}/dump.csv'",
    "ATTACH '{w}/db.duckdb' AS x",
    "EXPORT DATABASE '{w}/export'",
    "SELECT 1; COPY prompts TO '{w}/prompts/prompts.parquet'",
    "EXPLAIN ANALYZE COPY prompts TO '{w}/dump.csv'",
    "CREATE TABLE t AS SELECT 1",
    "SET enable_external_access = true",
    "INSTALL httpfs",
])
def test_statements_that_could_write_are_refused_and_work_is_unchanged(work, stmt, cli):
    before = tree_digest(work)
    r = cli("--work", str(work), stmt.format(w=work))
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "Traceback" not in r.stderr
    assert tree_digest(work) == before


def test_the_locked_connection_refuses_writes_even_past_the_statement_check(work):
    import duckdb

    before = tree_digest(work)
    with S.ReadOnlySQL(work) as db:
        for stmt in (f"COPY prompts TO '{work}/prompts/prompts.parquet'", f"COPY agents TO '{work}/x.csv'",
                     f"ATTACH '{work}/db.duckdb'", "SET enable_external_access = true",
                     "SET allowed_directories = ['/']", "SELECT * FROM read_csv('/etc/hostname')"):
            with pytest.raises(duckdb.Error):
                db.con.execute(stmt)
        assert db.query("SELECT count(*) FROM samples").column(0)[0].as_py() == 2  # still reads
    assert tree_digest(work) == before


def test_out_inside_work_is_refused(work, cli):
    before = tree_digest(work)
    r = cli("--work", str(work), "SELECT 1", "--format", "csv", "--out", str(work / "tables" / "samples.parquet"))
    assert r.returncode == 2 and "inside the work folder" in r.stderr
    assert tree_digest(work) == before


# ----------------------------------------------------------------------------- errors


def test_sql_errors_print_duckdbs_message_and_exit_2(work, cli):
    r = subprocess.run([sys.executable, "cli.py", "sql", "--work", str(work), "SELECT nope FROM prompts"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "Binder Error" in r.stderr and "nope" in r.stderr
    r = cli("--work", str(work), "SELEC 1")
    assert r.returncode == 2 and "Parser Error" in r.stderr


def test_missing_work_tables_or_prompts_say_what_to_run(tmp_path):
    with pytest.raises(VLPError, match="does not exist"):
        S.run_query(tmp_path / "nope", "SELECT 1")
    (tmp_path / "empty").mkdir()
    with pytest.raises(VLPError, match="is empty"):
        S.run_query(tmp_path / "empty", "SELECT 1")
    (tmp_path / "w" / "other").mkdir(parents=True)
    with pytest.raises(VLPError, match="build-tables"):
        S.run_query(tmp_path / "w", "SELECT 1")
    write_tables(tmp_path / "w2", *fixture_rows())
    assert S.run_query(tmp_path / "w2", "SELECT count(*) FROM agents").column(0)[0].as_py() == 5
    with pytest.raises(VLPError, match="build-prompts"):
        S.run_query(tmp_path / "w2", "SELECT count(*) FROM prompts")


def test_output_piped_into_a_reader_that_has_left_is_no_traceback(work):
    # `cli.py sql ... | head -1`: the reader is gone before the output is written (closed at once here:
    # the child needs far longer than that to start and run the query)
    proc = subprocess.Popen([sys.executable, "cli.py", "sql", "--work", str(work), "--format", "csv",
                             "SELECT * FROM range(200000)"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    rc = proc.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert rc == 141  # 128 + SIGPIPE, what a shell reports for a writer the pipe stopped


def _write_results(folder: Path, run: str, l2_first: float):
    """A per-sample results file as `cli.py evaluate` writes it (two samples of two scenes, 6 steps)."""
    from data.io import write_parquet_atomic
    from vlp.eval import evaluate as ev

    samples = pa.table({"sample_token": ["s0", "s1"], "scene_token": ["sc0", "sc1"],
                        "scene_name": ["scene-0", "scene-1"], "city": ["boston", "singapore"]})
    l2 = np.arange(12, dtype=float).reshape(2, 6)
    l2[0, 0] = l2_first
    col = np.zeros((2, 6), bool)
    col[1, 3] = True
    result = {"protocol": "stp3", "split": "val", "_arrays": {
        "tokens": ["s0", "s1"], "rows": np.array([0, 1]), "gt_mask": np.ones((2, 6), bool), "l2": l2,
        "col": col, "pred_col": col, "gt_col": np.zeros((2, 6), bool), "curb": None, "gt_curb": None}}
    write_parquet_atomic(ev.samples_path(folder / "eval-val.json"), ev.sample_results(result, samples, run))


def test_results_view_reads_per_sample_results_under_work_and_results_folders(work, tmp_path):
    _write_results(work / "baselines" / "const-vel", "const-vel", 0.5)
    _write_results(tmp_path / "runs" / "vlp", "vlp", 0.25)
    q = "SELECT run, city, step, l2, col FROM results WHERE sample_token = 's0' AND step = 0 ORDER BY run"
    assert S.run_query(work, q).to_pylist() == [
        {"run": "const-vel", "city": "boston", "step": 0, "l2": 0.5, "col": False}]
    both = S.run_query(work, q, results=[tmp_path / "runs"]).to_pylist()
    assert [r["run"] for r in both] == ["const-vel", "vlp"] and both[1]["l2"] == 0.25
    per_scene = S.run_query(work, "SELECT scene_token, sum(col::INT) AS n FROM results GROUP BY 1 ORDER BY 1")
    assert per_scene.to_pylist() == [{"scene_token": "sc0", "n": 0}, {"scene_token": "sc1", "n": 1}]


def test_results_view_is_empty_without_results_and_a_missing_folder_is_named(work, tmp_path):
    assert S.run_query(work, "SELECT count(*) AS n FROM results").to_pylist() == [{"n": 0}]
    with pytest.raises(VLPError, match="nowhere"):
        S.run_query(work, "SELECT 1", results=[tmp_path / "nowhere"])
