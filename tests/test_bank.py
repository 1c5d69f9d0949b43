"""Spec of `vlp/core/bank.py`: cached embeddings of a prompt variant -> one tensor + key -> row lookup."""
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from vlp.core.errors import VLPError
from data.io import sha256_file, write_json_atomic, write_parquet_atomic
from vlp.core.bank import TextBank, prompt_key
from artifacts import commit_prompts

REPO = Path(__file__).resolve().parents[1]
LM = "tiny-lm"
DIM = 8


def text_hash(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def vector_of(text: str, dim: int = DIM) -> np.ndarray:
    """The fake LM: a deterministic unit vector per text."""
    v = np.random.default_rng(int(text_hash(text)[:8], 16)).standard_normal(dim)
    return (v / np.linalg.norm(v)).astype(np.float32)


def write_cache(work, prompts: dict, lm: str = LM, dim: int = DIM, dtype: str = "float16", n_shards: int = 2, skip_texts=()):
    """Write WORK/prompts/prompts.parquet and WORK/embeddings/<lm>/ in the contract's format.

    prompts: key -> text (keys `<paradigm>/<kind>/<variant>/<token>`). Texts in `skip_texts` get
    no embedding (an incomplete cache).
    """
    work = Path(work)
    keys = list(prompts)
    parts = [k.split("/", 3) for k in keys]
    texts = [prompts[k] for k in keys]
    write_parquet_atomic(work / "prompts" / "prompts.parquet", pa.table({
        "key": keys, "paradigm": [p[0] for p in parts], "kind": [p[1] for p in parts],
        "variant": [p[2] for p in parts], "token": [p[3] for p in parts],
        "text": texts, "text_hash": [text_hash(t) for t in texts],
    }))
    commit_prompts(work)
    distinct = [t for t in dict.fromkeys(texts) if t not in skip_texts]
    cache = work / "embeddings" / lm
    value_type = pa.float16() if dtype == "float16" else pa.float32()
    shards = []
    for s, chunk in enumerate(np.array_split(np.arange(len(distinct)), n_shards)):
        rows = [distinct[i] for i in chunk]
        vecs = np.stack([vector_of(t, dim) for t in rows]) if rows else np.zeros((0, dim), np.float32)
        emb = pa.FixedSizeListArray.from_arrays(pa.array(vecs.astype(dtype).ravel(), type=value_type), dim)
        name = f"part-{s:05d}.parquet"
        write_parquet_atomic(cache / name, pa.table({
            "text_hash": [text_hash(t) for t in rows], "embedding": emb,
            "n_tokens": pa.array([len(t.split()) for t in rows], pa.int32()), "truncated": [False] * len(rows),
        }))
        shards.append({"file": name, "rows": len(rows), "sha256": sha256_file(cache / name)})
    write_json_atomic(cache / "manifest.json", {
        "format": 1, "lm": lm, "spec": {}, "weights": {"source": "test", "sha256": "0" * 64}, "dim": dim,
        "dtype": dtype, "pooling": "mean", "normalize": True, "max_length": 77, "software": "test",
        "rows": len(distinct), "shards": shards,
    })
    return work


PROMPTS = {
    "alp/ego/full/s1": "the ego car drives straight",
    "alp/fg/full/a1": "a parked car",
    "alp/fg/full/a2": "a parked car",  # identical text -> same row
    "alp/fg/full/a3": "a pedestrian crossing",
    "alp/lane/full/s1/e1": "a lane divider",
    "slp/ego/full/s1": "go straight: 0,1 0,2 0,3",
    "slp/ego/no-traj/s1": "go straight",
    "alp/fg/no-traj/a1": "a car",
}


@pytest.fixture
def work(tmp_path):
    return write_cache(tmp_path / "work", PROMPTS)


def test_loads_one_row_per_distinct_text_with_the_cached_vectors(work):
    bank = TextBank.load(work, LM)
    full = {k: t for k, t in PROMPTS.items() if "/full/" in k}
    assert len(bank.keys) == len(full) and len(bank) == len(set(full.values())) == 5
    assert bank.dim == DIM and bank.emb.dtype == torch.float32 and bank.emb.is_contiguous()
    keys = list(full)
    rows = bank.rows(keys)
    assert rows.dtype == np.int64
    for k, r in zip(keys, rows):  # each key's row holds its text's embedding (float16-rounded)
        assert np.allclose(bank.emb[r].numpy(), vector_of(full[k]), atol=2e-3)
        assert bank.hashes[int(r)].as_py() == text_hash(full[k])
    assert bank.rows(["alp/fg/full/a1"])[0] == bank.rows(["alp/fg/full/a2"])[0]  # identical texts share a row
    assert len(set(bank.rows(keys).tolist())) == 5


def test_variants_are_separate_banks(work):
    bank = TextBank.load(work, LM, variant="no-traj")
    assert len(bank.keys) == 2 and bank.variant == "no-traj"
    assert np.allclose(bank.emb[bank.rows([bank.key("slp", "ego", "s1")])[0]].numpy(), vector_of("go straight"), atol=2e-3)
    assert bank.key("alp", "fg", "a1") == prompt_key("alp", "fg", "no-traj", "a1") == "alp/fg/no-traj/a1"


def test_keys_restrict_the_bank_to_what_is_needed_and_dtype_is_honoured(work):
    bank = TextBank.load(work, LM, keys=["alp/fg/full/a1", "alp/fg/full/a2", "alp/fg/full/a1"], dtype=torch.float16)
    assert len(bank) == 1 and len(bank.keys) == 2 and bank.emb.dtype == torch.float16
    assert bank.rows(["alp/fg/full/a2", "alp/fg/full/a1"]).tolist() == [0, 0]


def test_small_and_large_lookups_agree(tmp_path):
    prompts = {f"alp/fg/full/t{i}": f"object {i % 37}" for i in range(500)}
    bank = TextBank.load(write_cache(tmp_path / "w", prompts, n_shards=3), LM)
    keys = list(prompts)[::-1]
    big = bank.rows(keys)  # vectorised Arrow join
    small = np.concatenate([bank.rows(keys[i : i + 7]) for i in range(0, len(keys), 7)])  # dict path
    assert (big == small).all() and len(bank) == 37
    assert (bank.rows(np.array(keys)) == big).all()


def test_unknown_keys_fail_with_counts_and_examples(work):
    bank = TextBank.load(work, LM)
    with pytest.raises(VLPError, match=r"2 of 3 prompt keys .*some are keys of variant\(s\) \['no-traj'\].*'alp/fg/full/nope', 'alp/fg/no-traj/a1'"):
        bank.rows(["alp/fg/full/a1", "alp/fg/full/nope", "alp/fg/no-traj/a1"])
    with pytest.raises(VLPError, match="1 of 1 prompt keys"):
        bank.rows(["x"])
    assert bank.rows([]).shape == (0,)


def test_a_text_without_embedding_fails_at_load_naming_the_embed_command(tmp_path):
    work = write_cache(tmp_path / "w", PROMPTS, skip_texts={"a parked car"})
    with pytest.raises(VLPError) as e:
        TextBank.load(work, LM)
    msg = str(e.value)
    assert "1 of 5 distinct texts (2 of 6 prompt keys" in msg
    assert "'alp/fg/full/a1'" in msg and "'alp/fg/full/a2'" in msg
    assert f"python cli.py embed --work {work} --lm {LM}" in msg
    # the other variant does not need that text: it loads
    assert len(TextBank.load(work, LM, variant="no-traj")) == 2


def test_missing_inputs_name_the_command_that_makes_them(tmp_path, work):
    with pytest.raises(VLPError, match=rf"no embedding cache for lm 'other'.*python cli.py embed --work {work} --lm other"):
        TextBank.load(work, "other")
    with pytest.raises(VLPError, match=r"no prompts of variant 'short' \(variants present: \['full', 'no-traj'\]\).*build-prompts .*--variants short"):
        TextBank.load(work, LM, variant="short")
    with pytest.raises(VLPError, match=r"no prompts table .*prompts.parquet.*build-prompts"):
        TextBank.load(tmp_path / "empty", LM)
    with pytest.raises(VLPError, match=r"1 of 2 requested prompt keys .*'alp/fg/full/zz'"):
        TextBank.load(work, LM, keys=["alp/fg/full/a1", "alp/fg/full/zz"])
    (work / "embeddings" / LM / "manifest.json").unlink()  # an interrupted embed run: shards but no manifest
    with pytest.raises(VLPError, match="unfinished embedding run"):
        TextBank.load(work, LM)


def _edit_manifest(work, **changes):
    path = work / "embeddings" / LM / "manifest.json"
    m = json.loads(path.read_text())
    m.update(changes)
    path.write_text(json.dumps(m))
    return m


def test_manifest_is_checked_against_the_request_and_the_shards(work):
    with pytest.raises(VLPError, match="the checkpoint's text_dim"):
        TextBank.load(work, LM, expect_dim=512)
    assert TextBank.load(work, LM, expect_dim=DIM).dim == DIM
    m = _edit_manifest(work, lm="someone-else")
    with pytest.raises(VLPError, match="field 'lm' is 'someone-else', expected 'tiny-lm'"):
        TextBank.load(work, LM)
    _edit_manifest(work, lm=LM, dim=16)
    with pytest.raises(VLPError, match=r"part-00000.parquet: column 'embedding' is fixed_size_list<.*\[8\], the manifest says fixed_size_list<float16>\[16\]"):
        TextBank.load(work, LM)
    _edit_manifest(work, dim=DIM, dtype="float32")
    with pytest.raises(VLPError, match="manifest says fixed_size_list<float32>"):
        TextBank.load(work, LM)
    shards = [dict(s) for s in m["shards"]]
    shards[1]["rows"] += 1
    _edit_manifest(work, dtype="float16", shards=shards)
    with pytest.raises(VLPError, match="part-00001.parquet: 3 rows, the manifest says 4"):
        TextBank.load(work, LM)
    _edit_manifest(work, shards=m["shards"] + [{"file": "part-00009.parquet", "rows": 1, "sha256": "0"}])
    with pytest.raises(VLPError, match="shard part-00009.parquet listed in the manifest is missing"):
        TextBank.load(work, LM)
    # a manifest whose `shards` has the wrong type: one line naming the field, not a traceback (issue 22)
    for bad, msg in [("part-00000.parquet", r"field 'shards' is a JSON str, expected a list"),
                     ([["part-00000.parquet", 3]], r"shards\[0\] is a JSON list, expected an object"),
                     ([{"file": "part-00000.parquet", "rows": "3"}], r"shards\[0\]: field 'rows' is '3', expected an integer >= 0"),
                     ([{"file": "../x.parquet", "rows": 3}], r"shards\[0\]: field 'file' is '../x.parquet'"),
                     ([{"file": "part-00000.parquet", "rows": 3, "sha256": 7}], r"shards\[0\]: field 'sha256' is 7")]:
        _edit_manifest(work, shards=bad)
        with pytest.raises(VLPError, match=msg):
            TextBank.load(work, LM)


def test_shard_checksums_are_verified_by_default(tmp_path):
    work = write_cache(tmp_path / "w", PROMPTS)
    path = work / "embeddings" / LM / "part-00000.parquet"
    # rewrite shard 0 with different values but the same rows: only the checksum can tell
    t = pq.read_table(path)
    vals = np.asarray(t.column("embedding").combine_chunks().flatten()).reshape(-1, DIM)[:, ::-1].copy()
    t = t.set_column(1, "embedding", pa.FixedSizeListArray.from_arrays(pa.array(vals.ravel(), pa.float16()), DIM))
    pq.write_table(t, path)
    with pytest.raises(VLPError, match=r"part-00000.parquet: sha256 does not match the manifest's .*"
                                       r"repair the cache with: python cli.py embed --work .* --lm tiny-lm --repair"):
        TextBank.load(work, LM)
    TextBank.load(work, LM, verify_sha256=False)  # the opt-out: only the checksum could tell


def test_both_shard_readers_give_the_exact_cached_values(tmp_path):
    prompts = {f"alp/fg/full/t{i}": f"object {i % 23}" for i in range(120)}
    work = write_cache(tmp_path / "w", prompts, n_shards=5)
    a = TextBank.load(work, LM, reader="duckdb")
    b = TextBank.load(work, LM, reader="pyarrow")
    assert torch.equal(a.emb, b.emb) and (a.rows(list(prompts)) == b.rows(list(prompts))).all()
    r = a.rows(["alp/fg/full/t5"])[0]
    assert torch.equal(a.emb[r], torch.from_numpy(vector_of("object 5").astype(np.float16).astype(np.float32)))
    with pytest.raises(ValueError):
        TextBank.load(work, LM, reader="pandas")


def test_a_text_in_two_shards_or_twice_in_one_is_taken_once_first_seen(work):
    cache = work / "embeddings" / LM
    t = pq.read_table(cache / "part-00000.parquet")
    doubled = pa.concat_tables([t, t.set_column(1, "embedding", pa.FixedSizeListArray.from_arrays(
        pa.array(np.zeros(t.num_rows * DIM, np.float16)), DIM))])  # repeated inside a shard, zeros second
    write_parquet_atomic(cache / "part-00002.parquet", doubled)
    m = _edit_manifest(work)
    _edit_manifest(work, shards=[{"file": "part-00002.parquet", "rows": doubled.num_rows,
                                       "sha256": sha256_file(cache / "part-00002.parquet")}] + m["shards"])  # read first
    bank = TextBank.load(work, LM)
    assert len(bank) == 5 and bank.emb.abs().sum(1).min() > 0  # never the zero copies
    r = bank.rows(["alp/fg/full/a3"])[0]
    assert np.allclose(bank.emb[r].numpy(), vector_of("a pedestrian crossing"), atol=2e-3)


def test_float32_caches_load_too(tmp_path):
    work = write_cache(tmp_path / "w", PROMPTS, dtype="float32", n_shards=1)
    bank = TextBank.load(work, LM)
    r = bank.rows(["alp/fg/full/a3"])[0]
    assert np.allclose(bank.emb[r].numpy(), vector_of("a pedestrian crossing"), atol=1e-7)


def test_loading_the_bank_never_imports_transformers(work):
    code = (
        "import sys; from vlp.core.bank import TextBank; import vlp.core.losses, vlp.core.raster;"
        f"b = TextBank.load({str(work)!r}, {LM!r}); b.rows(['alp/fg/full/a1']);"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('transformers', 'tokenizers', 'sentence_transformers') or m.startswith('pipeline.lm'));"
        "print('BAD', bad) if bad else print('OK', len(b))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "OK 5", out.stdout


def test_a_non_finite_embedding_is_refused_naming_its_shard_even_with_a_matching_checksum(tmp_path):
    work = write_cache(tmp_path / "w", PROMPTS)
    path = work / "embeddings" / LM / "part-00001.parquet"
    t = pq.read_table(path)
    vals = np.asarray(t.column("embedding").combine_chunks().flatten()).reshape(-1, DIM).copy()
    vals[:, 3] = np.nan  # every row: whichever the variant uses
    t = t.set_column(1, "embedding", pa.FixedSizeListArray.from_arrays(pa.array(vals.ravel(), pa.float16()), DIM))
    pq.write_table(t, path)
    m = json.loads((work / "embeddings" / LM / "manifest.json").read_text())
    m["shards"][1]["sha256"] = sha256_file(path)  # a consistent cache that still holds a NaN: never used
    _edit_manifest(work, shards=m["shards"])
    with pytest.raises(VLPError, match=r"part-00001.parquet: \d+ embedding row\(s\) hold NaN or inf .*--repair"):
        TextBank.load(work, LM)
