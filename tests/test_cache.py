"""The embedding cache: Parquet layout, cache key, locking, leftovers, corrupt shards, disk full.

Uses `EmbeddingCache` directly with synthetic vectors (no LM), so it is fast; the end-to-end
behaviour through `cli.py embed` is in tests/test_embed_cli.py.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from vlp.core.errors import VLPError
from pipeline import cache as C
from pipeline.lm_registry import get_spec

D = 8


def make_key(**over) -> C.CacheKey:
    spec = get_spec("minilm").to_dict() | {"dim": D}
    kw = dict(lm="minilm", spec=spec, weights={"kind": "hf-dir", "source": "/m", "sha256": "ab" * 32},
              dtype="float16", compute_dtype="fp32")
    kw |= over
    return C.CacheKey(**kw)


def rows(n, seed=0):
    rng = np.random.default_rng(seed)
    hashes = [hashlib.sha256(f"text {seed} {i}".encode()).hexdigest() for i in range(n)]
    emb = rng.standard_normal((n, D)).astype(np.float32)
    return hashes, emb, rng.integers(3, 90, n).astype(np.int32), rng.random(n) < 0.1


def test_cache_key_is_stable_across_processes_and_changes_with_every_input():
    key = make_key()
    code = ("from tests.test_cache import make_key; print(make_key().key)")
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=os.getcwd())
    assert other.stdout.strip() == key.key
    variants = [
        make_key(weights={"kind": "hf-dir", "source": "/m", "sha256": "cd" * 32}),
        make_key(dtype="float32"),
        make_key(compute_dtype="bf16"),
        make_key(spec=key.spec | {"pooling": "eot"}),
        make_key(lm="gpt2"),
    ]
    assert len({key.key, *(v.key for v in variants)}) == 1 + len(variants)
    # the path of the weights is provenance, not identity: same bytes elsewhere = same cache
    assert make_key(weights={"kind": "hf-dir", "source": "/elsewhere", "sha256": "ab" * 32}).key == key.key


def test_shard_split_is_deterministic_and_covers_every_text_once():
    hashes = rows(1000)[0]
    parts = [{h for h in hashes if C.shard_of(h, 3) == i} for i in range(3)]
    assert sum(map(len, parts)) == 1000 and set().union(*parts) == set(hashes)
    assert all(200 < len(p) < 470 for p in parts)
    assert C.parse_shard("2/3") == (2, 3) and C.parse_shard(None) == (0, 1)
    for bad in ("3/3", "a/b", "1", "-1/2"):
        with pytest.raises(VLPError, match="--shard"):
            C.parse_shard(bad)


def test_shard_file_layout_follows_the_contract(tmp_path):
    import duckdb

    cache = C.EmbeddingCache(tmp_path / "minilm", make_key())
    h, e, n, t = rows(300)
    entry = cache.commit(h, e, n, t)
    m = json.loads((tmp_path / "minilm" / "manifest.json").read_text())
    for f in ("format", "lm", "spec", "weights", "dim", "dtype", "pooling", "normalize", "max_length", "software",
              "rows", "shards"):
        assert f in m, f
    assert m["shards"] == [entry] and m["rows"] == 300 and m["dim"] == D and m["dtype"] == "float16"
    p = tmp_path / "minilm" / entry["file"]
    assert entry["file"] == "part-00000.parquet" and entry["sha256"] == C.sha256_file(p)
    f = pq.ParquetFile(p)
    schema = f.schema_arrow
    assert str(schema.field("embedding").type) == f"fixed_size_list<element: halffloat>[{D}]"
    assert str(schema.field("n_tokens").type) == "int32" and str(schema.field("truncated").type) == "bool"
    assert schema.metadata[b"vlp.cache_key"].decode() == cache.key.key == m["cache_key"]
    md = f.metadata
    assert md.num_row_groups == 1
    for j in range(md.num_columns):
        col = md.row_group(0).column(j)
        assert col.compression == "ZSTD"
        assert "BYTE_STREAM_SPLIT" not in col.encodings
        if col.path_in_schema.startswith("embedding"):
            assert not col.has_dictionary_page
    got = pq.read_table(p)
    assert got.column("text_hash").to_pylist() == h
    assert np.allclose(np.stack(got.column("embedding").to_numpy(zero_copy_only=False)), e, atol=2e-3)
    assert duckdb.sql(f"SELECT count(DISTINCT text_hash), sum(n_tokens) FROM '{p}'").fetchall() == [(300, int(n.sum()))]


def test_page_checksums_catch_a_flipped_byte(tmp_path):
    cache = C.EmbeddingCache(tmp_path / "c", make_key(dtype="float32"))
    entry = cache.commit(*rows(500))
    p = tmp_path / "c" / entry["file"]
    data = bytearray(p.read_bytes())
    col = pq.ParquetFile(p).metadata.row_group(0).column(1)  # embedding
    pos = col.data_page_offset + col.total_compressed_size // 2
    data[pos] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(OSError):
        pq.read_table(p, page_checksum_verification=True)
    bad = cache.verify(cache.read_manifest()).bad
    assert [b[0] for b in bad] == [entry["file"]] and "sha256 mismatch" in bad[0][1]


def test_manifest_lists_shards_in_order_and_refuses_another_key(tmp_path):
    root = tmp_path / "minilm"
    cache = C.EmbeddingCache(root, make_key())
    cache.commit(*rows(10, 0))
    cache.commit(*rows(20, 1))
    m = cache.read_manifest()
    assert [s["file"] for s in m["shards"]] == ["part-00000.parquet", "part-00001.parquet"] and m["rows"] == 30
    assert cache.committed_hashes(m) == set(rows(10, 0)[0]) | set(rows(20, 1)[0])
    other = C.EmbeddingCache(root, make_key(weights={"kind": "hf-dir", "source": "/new", "sha256": "ef" * 32}))
    with pytest.raises(VLPError, match=r"different inputs \(weights sha256 abababababab.*efefefefefef.*--rebuild"):
        other.check_key(m)
    with pytest.raises(VLPError, match="compute_dtype 'fp32' vs 'bf16'"):
        C.EmbeddingCache(root, make_key(compute_dtype="bf16")).commit(*rows(5, 2))
    assert cache.read_manifest()["rows"] == 30  # nothing mixed in


def test_leftovers_of_a_killed_run_are_removed_but_not_others_temp_files(tmp_path):
    root = tmp_path / "c"
    cache = C.EmbeddingCache(root, make_key())
    cache.commit(*rows(10))
    (root / "part-00001.parquet").write_bytes(b"written, never committed")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (root / f"part-00002.parquet.tmp-{dead.pid}").write_bytes(b"half")
    (root / f"manifest.json.tmp-{os.getpid()}").write_bytes(b"ours, alive")
    removed = cache.clean_leftovers()
    assert sorted(removed) == sorted(["part-00001.parquet", f"part-00002.parquet.tmp-{dead.pid}"])
    assert (root / f"manifest.json.tmp-{os.getpid()}").exists() and (root / "part-00000.parquet").exists()


def test_lock_refuses_a_live_run_and_takes_over_a_dead_ones(tmp_path):
    root = tmp_path / "c"
    root.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT);"
         "fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, str(os.getpid()).encode()); print('locked', flush=True);"
         "time.sleep(60)", str(root / "run-0of1.lock")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        cache = C.EmbeddingCache(root, make_key())
        with pytest.raises(VLPError, match=f"another embed \\(pid {holder.pid}\\) is already running on"):
            cache.acquire((0, 1))
        with pytest.raises(VLPError, match=f"pid {holder.pid}, shard 0/1"):
            cache.acquire((1, 2))  # a shard run of another split would embed the same texts
    finally:
        holder.kill()
        holder.wait()
    logs = []
    cache.acquire((0, 1), log=logs.append)
    assert logs == [f"taking over stale lock run-0of1.lock of pid {holder.pid} (not running)"]
    assert (root / "run-0of1.lock").read_text().strip() == str(os.getpid())
    cache.release()
    assert (root / "run-0of1.lock").read_text() == ""  # a clean exit leaves no pid


def test_shard_runs_of_one_split_may_run_together(tmp_path):
    a = C.EmbeddingCache(tmp_path / "c", make_key())
    b = C.EmbeddingCache(tmp_path / "c", make_key())
    a.acquire((0, 2))
    try:
        b.acquire((1, 2))
        b.release()
        with pytest.raises(VLPError, match="before --repair/--rebuild"):
            b.acquire((0, 1), exclusive=True)
    finally:
        a.release()


def test_disk_full_commits_nothing(tmp_path, monkeypatch):
    root = tmp_path / "c"
    cache = C.EmbeddingCache(root, make_key())
    cache.commit(*rows(10))
    before = (root / "manifest.json").read_bytes()

    def full(path, table, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(C, "write_parquet_atomic", full)
    with pytest.raises(VLPError, match="part-00001.parquet: disk full; nothing of this shard was committed"):
        cache.commit(*rows(10, 1))
    assert (root / "manifest.json").read_bytes() == before
    assert sorted(p.name for p in root.glob("part-*")) == ["part-00000.parquet"]


def test_concurrent_shard_commits_merge_into_one_manifest(tmp_path):
    root = tmp_path / "c"
    code = (
        "import sys; from tests.test_cache import make_key, rows; from pipeline import cache as C;"
        "c = C.EmbeddingCache(sys.argv[1], make_key()); i = int(sys.argv[2]); c.acquire((i, 2));"
        "[c.commit(*rows(7, seed=100 * i + j)) for j in range(15)]; c.release()"
    )
    procs = [subprocess.Popen([sys.executable, "-c", code, str(root), str(i)], cwd=os.getcwd(), stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    errs = [p.communicate(timeout=60)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    cache = C.EmbeddingCache(root, make_key())
    m = cache.read_manifest()
    assert len(m["shards"]) == 30 and m["rows"] == 210 and len({s["file"] for s in m["shards"]}) == 30
    assert cache.verify(m).bad == [] and len(cache.committed_hashes(m)) == 210
    assert sorted(p.name for p in root.glob("part-*")) == sorted(s["file"] for s in m["shards"])
