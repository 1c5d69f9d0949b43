"""Pieces -> prompt tables: keys (`vlp.core.contracts.prompt_key`), text hashes, one table per kind and
variant; `select_rows` picks the split's rows and the agents that get prompts (`gets_prompt`)."""
from __future__ import annotations

import numpy as np

from vlp.core.contracts import gets_prompt, prompt_key
from vlp.core.errors import VLPError
from pipeline.prompts.config import PromptConfig, parse_variants
from pipeline.prompts.kinds import Pieces, ego_pieces, fg_pieces, lane_pieces
from pipeline.prompts.templates import DROPS, GROUPS, TEMPLATE_VERSION
from pipeline.prompts.text import const_strings, index_of, join_strings, keep_rows, require_columns, str_column
from data.splits import resolve_split


_HASH_CON = None


def text_hashes(texts, with_distinct: bool = False):
    """sha256 hex of the UTF-8 text of each string (DuckDB's sha256: C++, all cores; the tests
    check it against hashlib). With `with_distinct`: (hashes, number of distinct hashes)."""
    import duckdb
    import pyarrow as pa

    global _HASH_CON
    if _HASH_CON is None:
        _HASH_CON = duckdb.connect(":memory:")
        _HASH_CON.execute("SET preserve_insertion_order = true")
    arr = texts.combine_chunks() if isinstance(texts, pa.ChunkedArray) else texts
    _HASH_CON.register("vlp_texts", pa.table({"text": arr}))
    try:
        out = _HASH_CON.sql("SELECT sha256(text) AS h FROM vlp_texts").to_arrow_table().column("h")
    finally:
        _HASH_CON.unregister("vlp_texts")
    out = out.combine_chunks().cast(pa.string())
    if len(out) != len(arr):
        raise VLPError(f"text_hashes: got {len(out)} hashes for {len(arr)} texts")
    if not with_distinct:
        return out
    _HASH_CON.register("vlp_hashes", pa.table({"h": out}))
    try:
        n = _HASH_CON.execute("SELECT count(DISTINCT h) FROM vlp_hashes").fetchall()[0][0]
    finally:
        _HASH_CON.unregister("vlp_hashes")
    return out, int(n)


PROMPT_COLUMNS = ("key", "paradigm", "kind", "token", "sample_token", "city", "split", "variant",
                  "text", "text_hash", "label", "template_version", "clip_tokens")


def prompt_schema():
    import pyarrow as pa

    s = pa.string()
    return pa.schema([("key", s), ("paradigm", s), ("kind", s), ("token", s), ("sample_token", s),
                      ("city", s), ("split", s), ("variant", s), ("text", s), ("text_hash", s),
                      ("label", s), ("template_version", pa.int32()), ("clip_tokens", pa.int32())])


def pieces_tables(p: Pieces, variants: tuple, city, split):
    """Yield (variant, pa.Table) for one kind: one table per variant."""
    import pyarrow as pa

    n = len(p.token)
    groups = GROUPS[(p.paradigm, p.kind)]
    full_text = full_hash = None
    for v in variants:
        same_as_full = DROPS[v] not in groups
        if same_as_full and full_text is not None:
            text, (hashes, distinct) = full_text, full_hash
        else:
            text = p.text(v)
            hashes, distinct = text_hashes(text, with_distinct=True)
            if v == "full" or same_as_full:
                full_text, full_hash = text, (hashes, distinct)
        p.extra[f"distinct/{v}"] = distinct
        n_tok = p.n_tokens(v)
        key = join_strings(const_strings(prompt_key(p.paradigm, p.kind, v, ""), n), p.token, sep="")  # + token
        yield v, pa.table({
            "key": key, "paradigm": const_strings(p.paradigm, n), "kind": const_strings(p.kind, n), "token": p.token,
            "sample_token": p.sample_token, "city": city, "split": split, "variant": const_strings(v, n),
            "text": text, "text_hash": hashes, "label": p.label,
            "template_version": pa.array(np.full(n, TEMPLATE_VERSION, dtype=np.int32)),
            "clip_tokens": pa.array(n_tok.astype(np.int32)),
        }, schema=prompt_schema())


def _lookup(sample_tokens, samples_tok, values):
    """values[index of sample token] for each sample token (all present: caller filtered)."""
    import pyarrow as pa

    idx = index_of(sample_tokens, samples_tok)
    if (idx < 0).any():
        raise VLPError(f"sample token {sample_tokens[int(np.flatnonzero(idx < 0)[0])]} not in table samples")
    return values.take(pa.array(idx))


def select_rows(samples, agents, lanes, split: str):
    """Filter to the split; agents to those that get prompts (`vlp.core.contracts.gets_prompt`: in_range
    and labelled). -> (samples, agents, lanes, scenes)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    require_columns(samples, "samples", ["sample_token", "scene_name", "city", "split"])
    require_columns(agents, "agents", ["sample_token", "label", "in_range"])
    require_columns(lanes, "lanes", ["sample_token"])
    scenes = resolve_split(split, samples)
    keep = index_of(str_column(samples, "scene_name"), sorted(scenes)) >= 0
    samples = keep_rows(samples, keep)
    stok = str_column(samples, "sample_token")
    in_range = agents.column("in_range").to_numpy(zero_copy_only=False)
    a_keep = (index_of(str_column(agents, "sample_token"), stok) >= 0) & \
        gets_prompt(np.asarray(str_column(agents, "label").to_pylist(), dtype=object), in_range)
    agents = keep_rows(agents, a_keep)
    lanes = keep_rows(lanes, index_of(str_column(lanes, "sample_token"), stok) >= 0)
    return samples, agents, lanes, scenes


def render_prompts(samples, agents, lanes, cfg: PromptConfig | None = None, progress: bool = False):
    """Yield (paradigm, kind, variant, pa.Table, Pieces) for every kind and variant (no I/O).

    `samples`, `agents`, `lanes` are pyarrow tables with the columns of docs/contracts.md,
    already filtered to the wanted split (see `select_rows`)."""
    cfg = cfg or PromptConfig()
    variants = parse_variants(cfg.variants)
    stok = str_column(samples, "sample_token")
    city = str_column(samples, "city")
    split = str_column(samples, "split")
    alp_ego, slp_ego = ego_pieces(samples, cfg)
    fg = fg_pieces(agents, cfg)
    fg_city, fg_split = _lookup(fg.sample_token, stok, city), _lookup(fg.sample_token, stok, split)
    lane = lane_pieces(lanes, cfg)
    ln_city, ln_split = _lookup(lane.sample_token, stok, city), _lookup(lane.sample_token, stok, split)
    for p, c, s in ((alp_ego, city, split), (fg, fg_city, fg_split), (lane, ln_city, ln_split),
                    (slp_ego, city, split)):
        for v, t in pieces_tables(p, variants, c, s):
            yield p.paradigm, p.kind, v, t, p
