"""The Python API of embedding (`pipeline.embed.embed_prompts`, `pipeline.embed.embed_controls`):
the same files as `cli.py embed` byte for byte, a summary instead of printed lines, the launcher's
shard taken from the environment. The tiny CLIP tower of tests/test_embed_cli.py stands in for an LM.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import cli
from pipeline.embed import embed_controls
from pipeline.embed import EmbedSummary, embed_prompts
from pipeline.lm_loading import save_random_model
from pipeline.lm_registry import register
from test_embed_cli import TINY, distinct, prompt_rows, write_prompts
from vlp.core.errors import VLPError


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    register(TINY)
    return save_random_model(TINY, tmp_path_factory.mktemp("models") / "tiny", seed=0)


def cache_files(work: Path, lm: str) -> dict[str, bytes]:
    root = work / "embeddings" / lm
    return {p.name: p.read_bytes() for p in sorted(root.iterdir()) if not p.name.endswith(".lock")}


def test_api_and_cli_write_byte_identical_caches(tmp_path, tiny, capsys):
    rows = prompt_rows(40)
    a, b = write_prompts(tmp_path / "a", rows), write_prompts(tmp_path / "b", rows)
    s = embed_prompts(a, TINY.id, weights=tiny, commit_every=16, progress=False)
    assert capsys.readouterr().out == ""  # the library prints nothing; the command prints its summary
    assert cli.main(["embed", "--work", str(b), "--lm", TINY.id, "--weights", str(tiny), "--commit-every", "16",
                     "--no-progress"]) == 0
    assert f"embedded {len(distinct(rows))} texts" in capsys.readouterr().out
    fa, fb = cache_files(a, TINY.id), cache_files(b, TINY.id)
    assert sorted(fa) == ["manifest.json", "part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    assert fa == fb  # every shard and the manifest, byte for byte
    assert isinstance(s, EmbedSummary) and s.manifest == a / "embeddings" / TINY.id / "manifest.json"
    assert (s.texts, s.pending, s.embedded, s.committed, s.truncated) == (40, 40, 40, 40, 0)
    assert s.shard == (0, 1) and s.weights == str(tiny) and s.seconds > 0 and not s.up_to_date


def test_summary_counts_limit_rerun_and_shards(tmp_path, tiny):
    work = write_prompts(tmp_path / "w", prompt_rows(30))
    s = embed_prompts(work, TINY.id, weights=tiny, limit=10, progress=False)
    assert (s.pending, s.embedded, s.committed) == (10, 10, 10)
    s = embed_prompts(work, TINY.id, weights=tiny, shard="1/2", progress=False)
    assert s.shard == (1, 2) and s.embedded == s.pending > 0
    assert s.shard_committed == s.shard_texts and s.committed == 10 + s.embedded
    assert s.counts().startswith(f"shard 1/2: {s.shard_texts} of its {s.shard_texts} texts committed")
    s = embed_prompts(work, TINY.id, weights=tiny, shard=(0, 2), progress=False)
    assert s.committed == 30
    again = embed_prompts(work, TINY.id, weights=tiny, progress=False)
    assert again.up_to_date and (again.pending, again.embedded, again.committed) == (0, 0, 30)
    assert again.counts() == "30 of 30 distinct prompt texts committed"


def test_the_launchers_rank_is_the_shard_and_a_second_shard_is_refused(tmp_path, tiny, monkeypatch):
    work = write_prompts(tmp_path / "w", prompt_rows(20))
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    s = embed_prompts(work, TINY.id, weights=tiny, progress=False)
    assert s.shard == (1, 2) and s.shard_committed == s.shard_texts < s.texts
    with pytest.raises(VLPError, match=r"launched as one of many \(torchrun RANK=1 WORLD_SIZE=2\)"):
        embed_prompts(work, TINY.id, weights=tiny, shard="0/2", progress=False)


def test_api_refusals_are_the_commands(tmp_path, tiny):
    work = write_prompts(tmp_path / "w", prompt_rows(8))
    embed_prompts(work, TINY.id, weights=tiny, progress=False)
    with pytest.raises(VLPError, match="dtype 'float16' vs 'float32'.*--rebuild"):
        embed_prompts(work, TINY.id, weights=tiny, store="float32", progress=False)
    assert embed_prompts(work, TINY.id, weights=tiny, store="float32", rebuild=True, progress=False).embedded == 8
    with pytest.raises(VLPError, match="--dim applies to --lm random only"):
        embed_prompts(work, TINY.id, weights=tiny, dim=8, progress=False)
    with pytest.raises(VLPError, match="no prompts table"):
        embed_prompts(tmp_path / "nothing", TINY.id, weights=tiny, progress=False)


def test_controls_from_python_equal_the_command(tmp_path, capsys):
    rows = prompt_rows(12)
    a, b = write_prompts(tmp_path / "a", rows), write_prompts(tmp_path / "b", rows)
    out = embed_controls(a, ["random"], dim=8, seed=3, progress=False)
    assert [s.lm for s in out] == ["random"] and out[0].embedded == 12
    assert cli.main(["embed", "--work", str(b), "--lm", "random", "--dim", "8", "--seed", "3", "--no-progress"]) == 0
    assert cache_files(a, "random") == cache_files(b, "random")
    assert json.loads((a / "embeddings" / "random" / "manifest.json").read_text())["pooling"] == "random"
    with pytest.raises(VLPError, match="is an LM, not a control"):
        embed_controls(a, ["minilm"])
    shutil.rmtree(a / "embeddings")
    assert embed_prompts(a, "random", dim=8, seed=3, progress=False).embedded == 12
    assert cache_files(a, "random") == cache_files(b, "random")
