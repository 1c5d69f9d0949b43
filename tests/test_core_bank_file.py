"""Spec of the exported bank file (`cli.py export-bank`, `vlp/core/bank_file.py`): one .safetensors or
.npz file holding a split's text bank that loads with the core alone and equals the cache's bank."""
import json
import struct
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from data.io import sha256_file, write_parquet_atomic
from test_bank import LM, PROMPTS, write_cache
from vlp.core.bank import TextBank
from vlp.core.bank import load_bank_file
from vlp.core.bank_file import BANK_FILE_FORMAT, read_safetensors, save_bank_file
from vlp.core.errors import VLPError
from artifacts import commit_prompts, commit_tables

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]
# prompts of two samples in two scenes: s1 (scene-a, train), s2 (scene-b, val)
SPLIT_PROMPTS = {**PROMPTS, "alp/ego/full/s2": "the ego car turns left", "slp/ego/full/s2": "turn left: 1,1 2,3",
                 "alp/fg/full/b1": "a parked car"}  # b1 (in s2) shares a1's text
SAMPLE_OF = {"s1": "s1", "a1": "s1", "a2": "s1", "a3": "s1", "s1/e1": "s1", "s2": "s2", "b1": "s2"}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    work = write_cache(tmp_path_factory.mktemp("bankfile") / "work", SPLIT_PROMPTS)
    prompts = pq.read_table(work / "prompts" / "prompts.parquet")
    tokens = [SAMPLE_OF[t] for t in prompts.column("token").to_pylist()]
    write_parquet_atomic(work / "prompts" / "prompts.parquet", prompts.append_column("sample_token", pa.array(tokens)))
    commit_prompts(work)
    write_parquet_atomic(work / "tables" / "samples.parquet", pa.table({
        "sample_token": ["s1", "s2"], "scene_name": ["scene-a", "scene-b"], "location": ["boston-seaport"] * 2,
        "city": ["boston"] * 2, "split": ["train", "val"]}))
    commit_tables(work)
    return work


def export(work, out, *extra):
    return subprocess.run([sys.executable, str(REPO / "cli.py"), "export-bank", "--work", str(work), "--lm", LM,
                           "--out", str(out), *extra], capture_output=True, text=True, cwd=REPO)


@pytest.mark.parametrize("suffix", [".safetensors", ".npz"])
def test_an_exported_bank_equals_the_cache_bank_and_says_where_it_came_from(work, tmp_path, suffix):
    out = tmp_path / f"bank{suffix}"
    r = export(work, out)
    assert r.returncode == 0, r.stderr
    assert f"wrote {out}" in r.stdout
    ref = TextBank.load(work, LM, progress=False)
    got = load_bank_file(out)
    assert got.keys.tolist() == ref.keys.to_pylist()
    assert torch.equal(got.emb, ref.emb) and got.emb.dtype == torch.float32
    np.testing.assert_array_equal(got.key_rows, ref.key_rows)
    assert got.hashes.tolist() == ref.hashes.to_pylist()
    keys = ["alp/fg/full/a2", "slp/ego/full/s2", "alp/lane/full/s1/e1"]
    np.testing.assert_array_equal(got.rows(keys), ref.rows(keys))
    assert got.rows(["alp/fg/full/a1"])[0] == got.rows(["alp/fg/full/b1"])[0]  # identical texts share a row
    np.testing.assert_array_equal(got.paradigm_rows("slp"), ref.paradigm_rows("slp"))
    m = got.manifest
    assert (m["format"], m["lm"], m["dim"], m["dtype"], m["variant"], m["split"]) == (BANK_FILE_FORMAT, LM, 8, "float16", "full", "all")
    assert m["source_manifest_sha256"] == sha256_file(work / "embeddings" / LM / "manifest.json")
    assert (m["rows"], m["keys"]) == (len(ref), len(ref.keys))
    assert TextBank.from_file(out, dtype=torch.float16).emb.dtype == torch.float16
    with pytest.raises(VLPError, match=r"bank file .*bank.* variant 'full', split 'all'.*export-bank"):
        got.rows(["alp/fg/full/nope"])


def test_a_split_holds_only_the_prompts_of_its_samples(work, tmp_path):
    out = tmp_path / "val.npz"
    assert export(work, out, "--split", "val").returncode == 0
    bank = load_bank_file(out)
    assert sorted(bank.keys.tolist()) == ["alp/ego/full/s2", "alp/fg/full/b1", "slp/ego/full/s2"]
    assert len(bank) == 3 and bank.manifest["split"] == "val"
    ref = TextBank.load(work, LM, progress=False)
    torch.testing.assert_close(bank.emb[bank.rows(["alp/fg/full/b1"])], ref.emb[ref.rows(["alp/fg/full/b1"])], rtol=0, atol=0)
    r = export(work, tmp_path / "none.npz", "--split", "val", "--variant", "no-traj")
    assert r.returncode == 2 and "no prompts of variant 'no-traj'" in r.stderr and "'val'" in r.stderr


def test_the_safetensors_file_is_what_the_safetensors_package_reads(work, tmp_path):
    st = pytest.importorskip("safetensors.numpy")
    out = tmp_path / "bank.safetensors"
    assert export(work, out).returncode == 0
    theirs = st.load_file(str(out))
    ours, meta = read_safetensors(out)
    assert set(theirs) == set(ours) == {"embedding", "key_rows", "key_offsets", "key_bytes", "text_hash"}
    for name in theirs:
        assert theirs[name].dtype == ours[name].dtype
        np.testing.assert_array_equal(theirs[name], ours[name])
    from safetensors import safe_open

    with safe_open(str(out), "np") as f:
        assert json.loads(f.metadata()["vlp_bank"])["lm"] == LM
    # and the other way round: a file the package writes reads here
    st.save_file({"embedding": np.ones((2, 3), np.float32)}, str(tmp_path / "theirs.safetensors"), metadata={"a": "b"})
    arrays, meta = read_safetensors(tmp_path / "theirs.safetensors")
    assert meta == {"a": "b"} and arrays["embedding"].tolist() == [[1.0] * 3] * 2


def test_the_export_is_atomic_and_refuses_a_bad_suffix(work, tmp_path, monkeypatch):
    r = export(work, tmp_path / "bank.pt")
    assert r.returncode == 2 and "must end in .safetensors or .npz" in r.stderr
    out = tmp_path / "bank.safetensors"
    bank = TextBank.load(work, LM, progress=False)
    save_bank_file(bank, out, {"lm": LM, "variant": "full", "split": "all"})
    before = out.read_bytes()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr("vlp.core.bank_file.write_safetensors", boom)
    with pytest.raises(RuntimeError):
        save_bank_file(bank, out, {"lm": LM, "variant": "full", "split": "all"})
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["bank.safetensors"]


def _damaged(path, how):
    b = bytearray(path.read_bytes())
    if how == "truncated":
        return bytes(b[: len(b) - 10])
    if how == "header":
        (n,) = struct.unpack("<Q", b[:8])
        return bytes(b[:8] + b"{" * n + b[8 + n :])
    if how == "length":
        return struct.pack("<Q", 1 << 40) + bytes(b[8:])
    if how == "nan":
        (n,) = struct.unpack("<Q", b[:8])
        h = json.loads(b[8 : 8 + n])
        at = 8 + n + h["embedding"]["data_offsets"][0]
        b[at : at + 2] = np.array([np.nan], np.float16).tobytes()
        return bytes(b)
    if how == "flipped":  # 16 bytes in the middle of the data (the embedding values)
        at = len(b) // 2
        b[at : at + 16] = bytes(x ^ 0xFF for x in b[at : at + 16])
        return bytes(b)
    return b"hello"


@pytest.mark.parametrize("how, message", [
    ("truncated", r"tensor '\w+': data_offsets .*truncated file\?"),
    ("header", "header is not valid JSON"),
    ("length", "header length .* does not fit"),
    ("nan", "the arrays' sha256 does not match the one in its metadata"),
    ("flipped", "the arrays' sha256 does not match the one in its metadata .*re-export it with: python cli.py export-bank"),
    ("tiny", "shorter than the 8-byte header length"),
])
def test_a_damaged_file_is_one_error_naming_the_file_and_the_problem(work, tmp_path, how, message):
    good = tmp_path / "good.safetensors"
    save_bank_file(TextBank.load(work, LM, dtype=torch.float16, progress=False), good, {"lm": LM, "variant": "full", "split": "all"})
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(_damaged(good, how))
    with pytest.raises(VLPError, match=message) as e:
        load_bank_file(bad)
    assert str(bad) in str(e.value)


def test_foreign_and_missing_files_are_refused(work, tmp_path):
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(VLPError, match=r"other.npz: npz has no 'metadata'"):
        load_bank_file(tmp_path / "other.npz")
    (tmp_path / "zip.npz").write_bytes(b"not a zip")
    with pytest.raises(VLPError, match=r"zip.npz: not a readable npz"):
        load_bank_file(tmp_path / "zip.npz")
    with pytest.raises(VLPError, match=r"no bank file .*missing.safetensors.*export-bank"):
        load_bank_file(tmp_path / "missing.safetensors")
    out = tmp_path / "b.npz"
    save_bank_file(TextBank.load(work, LM, progress=False), out, {"lm": LM, "variant": "full", "split": "all"})
    with pytest.raises(VLPError, match="has dim 8 but 16 is expected"):
        load_bank_file(out, expect_dim=16)


@pytest.mark.parametrize("suffix", [".safetensors", ".npz"])
def test_sixteen_flipped_data_bytes_are_refused_in_both_containers(work, tmp_path, suffix):
    good = tmp_path / f"good{suffix}"
    save_bank_file(TextBank.load(work, LM, progress=False), good, {"lm": LM, "variant": "full", "split": "all"})
    assert load_bank_file(good).manifest["arrays_sha256"]
    if suffix == ".npz":  # npz members are zip-stored: rewrite the embedding array with 16 bytes changed
        with np.load(good, allow_pickle=False) as z:
            held = {k: z[k] for k in z.files}
        raw = bytearray(held["embedding"].tobytes())
        raw[len(raw) // 2: len(raw) // 2 + 16] = bytes(x ^ 0xFF for x in raw[len(raw) // 2: len(raw) // 2 + 16])
        held["embedding"] = np.frombuffer(bytes(raw), held["embedding"].dtype).reshape(held["embedding"].shape)
        bad = tmp_path / "bad.npz"
        np.savez(bad, **held)
    else:
        bad = tmp_path / "bad.safetensors"
        bad.write_bytes(_damaged(good, "flipped"))
    with pytest.raises(VLPError, match=r"the arrays' sha256 does not match") as e:
        load_bank_file(bad)
    assert str(e.value).startswith(str(bad)) and "\n" not in str(e.value)


def test_a_format_1_file_without_a_checksum_still_loads_with_a_warning(work, tmp_path, caplog):
    """Files exported before the checksum (format 1) keep loading; the warning says they cannot be verified."""
    from vlp.core.bank_file import write_safetensors, bank_arrays

    bank = TextBank.load(work, LM, progress=False)
    new = tmp_path / "new.safetensors"
    save_bank_file(bank, new, {"lm": LM, "variant": "full", "split": "all"})
    meta = dict(load_bank_file(new).manifest, format=1)
    meta.pop("arrays_sha256")
    old = tmp_path / "old.safetensors"
    write_safetensors(old, bank_arrays(bank), {"vlp_bank": json.dumps(meta, sort_keys=True)})
    caplog.clear()
    b = load_bank_file(old)
    assert torch.equal(b.emb, load_bank_file(new).emb) and b.manifest["format"] == 1
    assert any("format 1 carries no checksum" in r.getMessage() for r in caplog.records)
    b = bytearray(old.read_bytes())  # the NaN check still guards such a file
    (n,) = struct.unpack("<Q", b[:8])
    at = 8 + n + json.loads(b[8: 8 + n])["embedding"]["data_offsets"][0]
    b[at: at + 4] = np.array([np.nan], np.float32).tobytes()
    old.write_bytes(bytes(b))
    with pytest.raises(VLPError, match="NaN or inf"):
        load_bank_file(old)
