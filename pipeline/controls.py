"""Control "LMs": targets for the VLP losses that are not a language model's, in the same cache.

Does the language matter? Each control is one more cache under `WORK/embeddings/<id>/`, written
by `cli.py embed --lm <id>` (from Python: `pipeline.embed.embed_prompts(work, "random", dim=384)`,
or `pipeline.embed.embed_controls(work, ["random", "shuffled:minilm", "fields"])`) with the same shards, manifest, resume and SQL view as an LM, read by
the same TextBank and trained by the same `train --lm <id>`. No model and no weights are loaded.

- `random`: a fixed Gaussian direction per distinct text (unit length, like the LMs' vectors),
  generated from the text's `text_hash` and `--seed` by a counter-based generator (splitmix64 +
  Box-Muller), so a text always gets the same vector, in any process, shard or chunk. The same
  identities as an LM's targets (identical texts share a row), no semantics. Dimension `--dim`
  (default: minilm's 384).
- `shuffled:<lm>`: `<lm>`'s cached vectors (embed `<lm>` first) permuted among the texts of the
  same prompt kind (alp/ego, alp/fg, alp/lane, slp/ego): texts are ordered by sha256 of
  `<seed>:<text_hash>` and each takes the vector of the next one (cyclically), so no text keeps
  its own vector. The same distribution of targets, wrong meaning. The permutation is over the
  prompt texts present when it is built; its cache key holds the text set, so prompts that change
  later are refused (`--rebuild`) rather than mixed.
- `fields`: no language at all: the prompt's structured fields read from `WORK/tables` as numbers
  (`FIELDS_LAYOUT`): kind, label (detection class / lane kind / ego), box (position, l w h,
  heading as sin/cos), lane points, future trajectory (as the text writes it: offsets from the
  agent's printed position, the ego's from the origin) with its mask, the ego's speed and the
  command. Values are rounded as the text prints them (0.1 m, 1 degree), and the groups a variant
  drops (`no-traj`, ...) are zero, so the loss sees the same ground truth as from the text. A text
  shared by several prompts takes the fields of the first of them by key. Not normalised.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from vlp.core.contracts import COMMANDS, PROMPT_KINDS
from vlp.core.errors import VLPError
from data.io import fingerprint, sha256_file
from pipeline.lm_registry import FIELDS_DIM, FIELDS_LAYOUT, control_spec
from pipeline.lm_loading import WeightsInfo
from vlp.core.manifest import EMBEDDINGS_FORMAT, read_manifest
from pipeline import prompts as P
from vlp.core.log import progress as progress_bar
from data.tables import load_table
from vlp.core.manifest import verify_listed_file
from vlp.core.fileio import read_parquet, read_parquet_schema

CONTROL_FORMAT = 1  # bump by hand when a control's vectors change for the same inputs
# fields vector layout: (slot, width, the prompt field group that fills it or None)
_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def fields_slots() -> dict:
    out, at = {}, 0
    for name, width, group in FIELDS_LAYOUT:
        out[name] = (at, at + width, group)
        at += width
    return out


@dataclass(frozen=True)
class Control:
    """What `cli.py embed` needs of a control: its spec, weights stand-in and a vector function."""

    spec: object  # LMSpec (arch "control")
    weights: object  # lm_loading.WeightsInfo (kind "control"): identifies the control's inputs
    vectors: object  # callable(hashes: list[str]) -> (n, D) float32


# ----------------------------------------------------------------------------- specs


def resolve(lm: str, work: Path, dim: int | None = None, seed: int = 0) -> Control:
    """The control for `cli.py embed --lm <lm>` over WORK (reads tables / the source cache lazily)."""
    spec = control_spec(lm, dim)
    work = Path(work)
    inputs = {"control": spec.pooling, "format": CONTROL_FORMAT, "seed": seed, "dim": spec.dim}
    if spec.pooling == "random":
        w = WeightsInfo("control", f"{spec.description}; seed {seed}", None, fingerprint(inputs))
        return Control(spec, w, lambda hashes: random_vectors(hashes, spec.dim, seed))
    if spec.pooling == "fields":
        inputs = {**inputs, "layout": [list(x) for x in FIELDS_LAYOUT]}
        w = WeightsInfo("control", f"{spec.description}; read from {work / 'tables'}", None, fingerprint(inputs))
        state = {}

        def fields(hashes):
            if "table" not in state:
                state["table"] = fields_table(work)
            return lookup(state["table"], hashes, "fields (WORK/tables)")

        return Control(spec, w, fields)
    # shuffled:<src>
    src = lm.split(":", 1)[1]
    src_root = work / "embeddings" / src
    src_man = read_source_manifest(src_root, src, work)
    spec = replace(spec, width=int(src_man["dim"]), normalize=bool(src_man.get("normalize", True)))
    kinds = prompt_kinds(work)
    texts = fingerprint({k: hashlib.sha256("\n".join(sorted(h)).encode()).hexdigest() for k, h in kinds.items()})
    inputs = {**inputs, "dim": spec.dim, "source": src, "source_cache_key": src_man.get("cache_key"), "texts": texts}
    w = WeightsInfo("control", f"{spec.description}; source {src_root}, seed {seed}", None, fingerprint(inputs))
    state = {}

    def shuffled(hashes):
        if "table" not in state:
            state["table"] = shuffled_table(src_root, kinds, seed)
        return lookup(state["table"], hashes, f"shuffled:{src}")

    return Control(spec, w, shuffled)


# ----------------------------------------------------------------------------- random


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on uint64 (wrapping arithmetic)."""
    x = x ^ (x >> np.uint64(30))
    x = x * np.uint64(0xBF58476D1CE4E5B9)
    x = x ^ (x >> np.uint64(27))
    x = x * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def hash_keys(hashes, seed: int = 0) -> np.ndarray:
    """(n,) uint64 keys: all 256 bits of each sha256 hex text_hash folded with splitmix64, and `seed`."""
    if len(hashes) == 0:
        return np.zeros(0, dtype=np.uint64)
    bad = next((h for h in hashes if not (isinstance(h, str) and len(h) == 64)), None)
    try:
        raw = bytes.fromhex("".join(hashes)) if bad is None else b""
    except ValueError:
        bad = next(h for h in hashes if not all(c in "0123456789abcdefABCDEF" for c in h))
    if bad is not None:
        raise VLPError(f"text_hash {bad!r} is not a sha256 hex digest")
    words = np.frombuffer(raw, dtype=">u8").astype(np.uint64).reshape(len(hashes), 4)  # (n, 4)
    with np.errstate(over="ignore"):
        key = _splitmix64(np.full(len(hashes), seed, dtype=np.uint64) + np.uint64(0x9E3779B97F4A7C15))
        for j in range(4):
            key = _splitmix64(key ^ words[:, j])
    return key


def random_vectors(hashes, dim: int, seed: int = 0, chunk: int = 4096) -> np.ndarray:
    """(n, dim) float32 unit vectors, each a function of (its text_hash, seed, dim) alone.

    Coordinates are N(0, 1) by Box-Muller on 24-bit uniforms from splitmix64(key + counter)
    (float32 throughout: the vector is a direction, float16-stored)."""
    keys = hash_keys(hashes, seed)
    out = np.empty((len(keys), dim), dtype=np.float32)
    half = (dim + 1) // 2
    ctr = (np.arange(1, 2 * half + 1, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15))[None, :]  # (1, 2h)
    with np.errstate(over="ignore"):
        for s in range(0, len(keys), chunk):
            bits = _splitmix64(keys[s : s + chunk, None] + ctr)  # (c, 2h) uint64
            u = (bits >> np.uint64(40)).astype(np.float32)  # (c, 2h) 24-bit integers
            u += np.float32(0.5)
            u *= np.float32(1.0 / (1 << 24))  # in (0, 1)
            r = np.sqrt(np.float32(-2.0) * np.log(u[:, :half]))  # (c, h) Box-Muller radius
            t = np.float32(2.0 * np.pi) * u[:, half:]  # (c, h) angle
            g = out[s : s + chunk]  # (c, dim) view
            g[:, :half] = r * np.cos(t)
            g[:, half:] = (r * np.sin(t))[:, : dim - half]
            g /= np.sqrt(np.einsum("ij,ij->i", g, g))[:, None]
    return out


# ----------------------------------------------------------------------------- shared lookups


@dataclass
class VectorTable:
    hashes: dict  # text_hash -> row
    vectors: np.ndarray  # (n, D) float32


def lookup(table: VectorTable, hashes, what: str) -> np.ndarray:
    rows = np.fromiter((table.hashes.get(h, -1) for h in hashes), dtype=np.int64, count=len(hashes))
    if (rows < 0).any():
        bad = [h for h, r in zip(hashes, rows) if r < 0]
        raise VLPError(f"control {what}: {len(bad)} text_hash(es) are not prompt texts, e.g. {bad[0]}")
    return table.vectors[rows]


def _prompts(work: Path, columns: list[str]):
    path = work / "prompts" / "prompts.parquet"
    make = f"python cli.py build-prompts --dataroot DATAROOT --work {work}"
    if not path.is_file():
        raise VLPError(f"no prompts table {path}; run `{make}` first")
    verify_listed_file(path, "prompts", f"rebuild it with `{make}`", "prompts table")
    names = read_parquet_schema(path).names
    missing = [c for c in columns if c not in names]
    if missing:
        raise VLPError(f"{path}: prompts table has no column(s) {', '.join(missing)} (rebuild it with build-prompts)")
    return read_parquet(path, columns=columns, fix=f"rebuild it with `{make}`")


def prompt_kinds(work: Path) -> dict:
    """{"alp/fg": set of text_hash, ...}: the distinct texts of each prompt kind (a text in two
    kinds counts for the first in build order)."""
    t = _prompts(work, ["paradigm", "kind", "text_hash"]).to_pydict()
    out: dict = {f"{p}/{k}": set() for p, k in PROMPT_KINDS}
    seen: set = set()
    for order in PROMPT_KINDS:
        name = "/".join(order)
        for p, k, h in zip(t["paradigm"], t["kind"], t["text_hash"]):
            if (p, k) == order and h not in seen:
                out[name].add(h)
                seen.add(h)
    other = {f"{p}/{k}" for p, k in zip(t["paradigm"], t["kind"])} - set(out)
    if other:
        raise VLPError(f"{work / 'prompts' / 'prompts.parquet'}: unknown prompt kind(s) {sorted(other)}")
    return {k: v for k, v in out.items() if v}


# ----------------------------------------------------------------------------- shuffled


def read_source_manifest(root: Path, src: str, work: Path) -> dict:
    m = root / "manifest.json"
    man = read_manifest(m, "embeddings", EMBEDDINGS_FORMAT, f"run `python cli.py embed --work {work} --lm {src}` first",
                        missing=f"--lm shuffled:{src} permutes {src}'s cache, but it is missing")
    for f in ("dim", "shards", "cache_key"):
        if f not in man:
            raise VLPError(f"{m}: manifest has no field {f!r}")
    return man


def _read_cache(root: Path, manifest: dict) -> tuple[list, np.ndarray]:
    """Every committed (text_hash, vector) of a cache, shards checked against their sha256."""

    hashes, parts = [], []
    for s in manifest["shards"]:
        p = root / s["file"]
        if not p.is_file() or sha256_file(p) != s.get("sha256"):
            raise VLPError(f"{p}: shard listed in {root / 'manifest.json'} is missing or does not match its sha256; "
                           f"run `python cli.py embed --repair` for that LM")
        t = read_parquet(p, columns=["text_hash", "embedding"])
        hashes += t.column("text_hash").to_pylist()
        col = t.column("embedding").combine_chunks()
        parts.append(col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), manifest["dim"]))
    vecs = np.concatenate(parts) if parts else np.zeros((0, manifest["dim"]), np.float32)
    return hashes, vecs


def derangement_order(hashes, seed: int) -> list:
    """`hashes` ordered by sha256 of `<seed>:<hash>`: text i takes the vector of text i+1 (cyclic)."""
    return sorted(hashes, key=lambda h: hashlib.sha256(f"{seed}:{h}".encode()).digest())


def shuffled_table(src_root: Path, kinds: dict, seed: int) -> VectorTable:
    man = read_source_manifest(src_root, src_root.name, src_root.parent.parent)
    src_hashes, src_vecs = _read_cache(src_root, man)
    row = {h: i for i, h in enumerate(src_hashes)}
    need = [h for hs in kinds.values() for h in hs if h not in row]
    if need:
        raise VLPError(f"{len(need)} prompt texts have no vector in {src_root} (e.g. text_hash {need[0]}); run "
                       f"`python cli.py embed --work {src_root.parent.parent} --lm {src_root.name}` first")
    out_hash, out_rows = {}, []
    for hs in kinds.values():
        order = derangement_order(hs, seed)
        for i, h in enumerate(order):
            out_hash[h] = len(out_rows)
            out_rows.append(row[order[(i + 1) % len(order)]])  # a kind with one text keeps it (nothing to swap)
    return VectorTable(out_hash, src_vecs[np.asarray(out_rows, dtype=np.int64)])


# ----------------------------------------------------------------------------- fields


def fields_table(work: Path) -> VectorTable:
    """The fields vector of every distinct prompt text of WORK (first prompt by key per text)."""

    cols = ["key", "paradigm", "kind", "token", "variant", "text_hash"]
    t = _prompts(work, cols).to_pydict()
    order = np.argsort(np.asarray(t["key"], dtype=object), kind="stable")
    hashes = np.asarray(t["text_hash"], dtype=object)[order]
    _, first = np.unique(hashes, return_index=True)
    pick = order[np.sort(first)]  # one prompt per distinct text
    sel = {c: [t[c][i] for i in pick] for c in cols}
    tables = {}
    for name in ("samples", "agents", "lanes"):
        p = work / "tables" / f"{name}.parquet"
        if not p.is_file():
            raise VLPError(f"--lm fields reads {p}, which is missing; run `python cli.py build-tables --dataroot "
                           f"DATAROOT --work {work}`")
        tables[name] = load_table(work, name)  # sha256 against the tables manifest, page CRCs
    vecs = fields_vectors(sel["paradigm"], sel["kind"], sel["token"], sel["variant"], tables["samples"],
                          tables["agents"], tables["lanes"])
    return VectorTable({h: i for i, h in enumerate(sel["text_hash"])}, vecs)


def fields_vectors(paradigm, kind, token, variant, samples, agents, lanes) -> np.ndarray:
    """(n, FIELDS_DIM) float32 for prompts given by (paradigm, kind, token, variant) columns, from the
    samples / agents / lanes pyarrow tables (docs/contracts.md columns)."""
    n = len(token)
    out = np.zeros((n, FIELDS_DIM), dtype=np.float32)
    slot = fields_slots()
    pk = np.array([f"{p}/{k}" for p, k in zip(paradigm, kind)], dtype=object)
    token = np.asarray(token, dtype=object)
    labels = list(P.LABEL_PHRASES) + list(P.LANE_PHRASES) + ["ego"]

    def rows_of(table, col, name, idx):
        pos = P.index_of(list(token[idx]), P.str_column(table, col))
        if (pos < 0).any():
            raise VLPError(f"prompt token {token[idx][int(np.flatnonzero(pos < 0)[0])]} is not a {col} of table {name}")
        return table.take(pos)

    def put(name, idx, values):
        a, b, _ = slot[name]
        out[idx, a:b] = values

    for ki, name in enumerate("/".join(k) for k in PROMPT_KINDS):
        idx = np.flatnonzero(pk == name)
        if len(idx):
            put("kind", idx, np.eye(4, dtype=np.float32)[ki])
    tenths = lambda v: P.to_tenths(v) / 10.0  # noqa: E731 - as the text prints it

    ego = np.flatnonzero((pk == "alp/ego") | (pk == "slp/ego"))
    if len(ego):
        s = rows_of(samples, "sample_token", "samples", ego)
        mask = P.fixed_array(s.column("ego_fut_mask"), (6,)).astype(bool)
        fut = np.where(mask[..., None], tenths(np.nan_to_num(P.fixed_array(s.column("ego_fut_traj"), (6, 2)))), 0.0)
        put("traj", ego, fut.reshape(len(ego), 12) / 10)
        put("traj_mask", ego, mask)
        alp = pk[ego] == "alp/ego"
        l, w, h = P.PromptConfig().ego_size
        put("label", ego[alp], np.eye(15, dtype=np.float32)[labels.index("ego")])
        put("box", ego[alp], [0, 0, tenths(l) / 10, tenths(w) / 10, tenths(h) / 10, 0, 1])
        slp = ego[~alp]
        speed = tenths(P.fixed_array(s.column("ego_status"), (6,))[~alp, 5])
        put("speed", slp, speed[:, None] / 10)
        cmd = P.str_column(s, "command").to_pylist()
        put("command", slp, np.eye(3, dtype=np.float32)[[COMMANDS.index(c) for c, a in zip(cmd, alp) if not a]])
    fg = np.flatnonzero(pk == "alp/fg")
    if len(fg):
        a = rows_of(agents, "token", "agents", fg)
        col = {c: a.column(c).to_numpy().astype(np.float64) for c in ("x", "y", "l", "w", "h", "yaw")}
        put("label", fg, np.eye(15, dtype=np.float32)[[labels.index(v) for v in P.str_column(a, "label").to_pylist()]])
        deg = np.radians(np.sign(np.degrees(col["yaw"])) * np.floor(np.abs(np.degrees(col["yaw"])) + 0.5))
        x, y = tenths(col["x"]), tenths(col["y"])
        put("box", fg, np.stack([x / 30, y / 15, tenths(col["l"]) / 10, tenths(col["w"]) / 10,
                                 tenths(col["h"]) / 10, np.sin(deg), np.cos(deg)], 1))
        mask = P.fixed_array(a.column("fut_mask"), (6,)).astype(bool)
        fut = tenths(np.nan_to_num(P.fixed_array(a.column("fut_traj"), (6, 2)))) - np.stack([x, y], 1)[:, None]
        put("traj", fg, np.where(mask[..., None], fut, 0.0).reshape(len(fg), 12) / 10)
        put("traj_mask", fg, mask)
    ln = np.flatnonzero(pk == "alp/lane")
    if len(ln):
        r = rows_of(lanes, "token", "lanes", ln)
        kinds = P.str_column(r, "kind").to_pylist()
        xt, yt = P.lane_points(r.column("points"), kinds, 4)
        put("label", ln, np.eye(15, dtype=np.float32)[[labels.index(k) for k in kinds]])
        put("lane", ln, np.stack([xt / 300, yt / 150], 2).reshape(len(ln), 8))
    for v in set(variant):  # a variant's dropped group is zero, as it is absent from its text
        drop = P.DROPS.get(v)
        if v not in P.DROPS:
            raise VLPError(f"prompts: unknown variant {v!r}")
        rows = np.flatnonzero(np.asarray(variant, dtype=object) == v)
        for a, b, g in slot.values():
            if g is not None and g == drop:
                out[rows, a:b] = 0.0
    return out


# ----------------------------------------------------------------------------- embedding


def embed_control(cache, control: Control, pending: list, commit_every: int, progress: bool = True) -> int:
    """Commit the control's vectors of `pending` text hashes, `commit_every` rows per shard (the
    embed run's resume unit). Returns the number of rows committed."""
    n = 0
    with progress_bar(total=len(pending), unit="rows", desc=f"embed {control.spec.id}", disable=not progress) as bar:
        for start in range(0, len(pending), commit_every):
            chunk = pending[start : start + commit_every]
            emb = control.vectors(chunk)  # (n, D) float32
            if not np.isfinite(emb).all():
                raise VLPError(f"{control.spec.id}: non-finite vector for text_hash "
                               f"{chunk[int(np.flatnonzero(~np.isfinite(emb).all(1))[0])]}; nothing committed")
            cache.commit(chunk, emb, np.zeros(len(chunk), np.int32), np.zeros(len(chunk), bool))
            n += len(chunk)
            bar.update(len(chunk))
    return n
