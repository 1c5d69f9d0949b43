"""A text bank as one file another codebase loads with the core alone (numpy + torch).

`cli.py export-bank` writes it (`save_bank_file`); `read_bank_file(path)` reads and checks it, and
`vlp.core.bank.load_bank_file(path)` (= `TextBank.from_file`) makes it a `TextBank`. Two containers, the same content:

- **`.safetensors`**: 8-byte little-endian header length N, N bytes of JSON header
  (`{name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {str: str}}`, padded
  with spaces to a multiple of 8), then the raw little-endian tensor bytes, offsets relative to
  the end of the header. Read here with numpy (the `safetensors` package is not needed; files
  written here load with `safetensors.numpy.load_file` too). Tensors: `embedding (M, D)` F16|F32,
  `key_rows (K,)` I64, `key_offsets (K+1,)` I64 + `key_bytes (total,)` U8 (the keys' UTF-8 bytes,
  concatenated), `text_hash (M, 64)` U8 (ASCII hex). `__metadata__["vlp_bank"]` is the provenance
  JSON below.
- **`.npz`** (`np.load(allow_pickle=False)`): `embedding`, `key_rows`, `keys` (K,) fixed-width
  unicode, `text_hash (M, 64)` uint8, `metadata` a 0-d unicode array holding the provenance JSON.

Provenance (`bank.manifest` after loading): `format` (BANK_FILE_FORMAT), `lm`, `dim`, `dtype`,
`variant`, `split`, `rows` (M), `keys` (K), `source_manifest_sha256` (the sha256 of the embedding
cache's manifest.json the bank came from), `cache_key`, `software`, and `arrays_sha256`: the
sha256 of the arrays (`arrays_sha256()`: each array's name, dtype, shape and little-endian bytes,
in name order), which `load_bank_file` checks before it uses any value. Format 1 (before the
checksum) still loads, with a warning that it cannot be verified; re-exporting gives format 2. Rows are per distinct text
(as in the cache-backed bank), so a row doubles as the text id of the losses.

Format 3 (`export-bank --targets`) may add the host's ground truth: the `tgt_*` arrays (covered by
`arrays_sha256`) and a `targets` entry in the provenance (`vlp/core/targets.py`), read into
`bank.targets` (None without them). Formats 1 and 2 (no targets) are still read.
"""
from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path

import numpy as np

from vlp.core.errors import VLPError
from vlp.core.fileio import atomic_path, sha256_file
from vlp.core.log import get_logger
from vlp.core.targets import BankTargets

BANK_FILE_FORMAT = 3  # 3: optional targets (tgt_* arrays); 2: arrays_sha256 in the metadata; 1 (no checksum): read, with a warning
READ_FORMATS = (1, 2, 3)
SUFFIXES = (".safetensors", ".npz")
_ST_DTYPES = {"F16": np.float16, "F32": np.float32, "I64": np.int64, "U8": np.uint8}
_ST_NAMES = {np.dtype(v).str.lstrip("<>|="): k for k, v in _ST_DTYPES.items()}  # 'f2' -> 'F16', ...
_MAX_HEADER = 100 << 20  # the safetensors package's own limit
_TENSORS = ("embedding", "key_rows", "key_offsets", "key_bytes", "text_hash")
_META_FIELDS = ("format", "lm", "dim", "dtype", "variant", "split")


def bank_file_kind(path: Path) -> str:
    """The container of a bank file by its suffix (`.safetensors` | `.npz`); VLPError for any other."""
    if path.suffix not in SUFFIXES:
        raise VLPError(f"{path}: a bank file must end in {' or '.join(SUFFIXES)}, got {path.suffix or 'no suffix'!r}")
    return path.suffix


def count_nonfinite_rows(a: np.ndarray, rows: int = 8192) -> int:
    """Rows of `a (n, D)` with a NaN or inf, checked in blocks (no (n, D) temporary)."""
    return sum(int((~np.isfinite(a[i : i + rows]).all(axis=1)).sum()) for i in range(0, len(a), rows))


def _as_str_list(values) -> list[str]:
    return values.to_pylist() if hasattr(values, "to_pylist") else [str(v) for v in values]


def arrays_sha256(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the arrays in name order: for each, `name`, dtype (little-endian str), shape, then
    its C-order little-endian bytes. The same for both containers' arrays (the npz stores `keys`
    as unicode, the safetensors file as key_offsets + key_bytes: each file hashes what it holds)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.asarray(arrays[name])
        le = a.astype(a.dtype.newbyteorder("<"), copy=False) if a.dtype.byteorder == ">" else a
        h.update(f"{name}|{le.dtype.str}|{list(a.shape)}|".encode())
        h.update(np.ascontiguousarray(le).tobytes())
    return h.hexdigest()


def bank_arrays(bank) -> dict[str, np.ndarray]:
    """The arrays of a `TextBank` in the file's layout (numpy, little-endian)."""
    emb = bank.emb.detach().cpu().numpy()  # (M, D)
    keys = _as_str_list(bank.keys)
    hashes = _as_str_list(bank.hashes)
    enc = [k.encode("utf-8") for k in keys]
    offsets = np.zeros(len(enc) + 1, dtype=np.int64)
    np.cumsum([len(b) for b in enc], out=offsets[1:])
    text_hash = np.frombuffer("".join(hashes).encode("ascii"), dtype=np.uint8).reshape(len(hashes), -1) if hashes \
        else np.zeros((0, 64), dtype=np.uint8)
    return {
        "embedding": np.ascontiguousarray(emb),
        "key_rows": np.ascontiguousarray(bank.key_rows, dtype=np.int64),
        "key_offsets": offsets,
        "key_bytes": np.frombuffer(b"".join(enc), dtype=np.uint8),
        "text_hash": np.ascontiguousarray(text_hash),
    }


def save_bank_file(bank, path, metadata: dict, targets: BankTargets | None = None) -> Path:
    """Write `bank` (a `TextBank`) to `path` (.safetensors | .npz) atomically (temp file + os.replace).

    `metadata` is the provenance (at least `lm`, `variant`, `split`); `format`, `dim`, `dtype`,
    `rows` and `keys` are filled in here. `targets`: the host's ground truth to store beside the
    embeddings (`vlp.core.targets.BankTargets`; `export-bank --targets`)."""
    path = Path(path)
    kind = bank_file_kind(path)
    arrays = bank_arrays(bank)
    emb = arrays["embedding"]
    if emb.dtype not in (np.float16, np.float32):
        raise VLPError(f"{path}: the bank's embeddings are {emb.dtype}, a bank file holds float16 or float32")
    meta = {"format": BANK_FILE_FORMAT, **metadata, "dim": int(emb.shape[1]), "dtype": str(emb.dtype),
            "rows": int(emb.shape[0]), "keys": int(len(arrays["key_rows"]))}
    extra = {} if targets is None else targets.arrays()
    if targets is not None:
        meta["targets"] = targets.metadata()
    with atomic_path(path) as tmp:
        if kind == ".npz":
            keys = np.array(_as_str_list(bank.keys), dtype=str)
            if keys.dtype == np.float64:  # an empty list
                keys = keys.astype("<U1")
            held = {"embedding": emb, "key_rows": arrays["key_rows"], "keys": keys, "text_hash": arrays["text_hash"], **extra}
            meta["arrays_sha256"] = arrays_sha256(held)
            with open(tmp, "wb") as f:
                np.savez(f, **held, metadata=np.array(json.dumps(meta, sort_keys=True)))
        else:
            meta["arrays_sha256"] = arrays_sha256({**arrays, **extra})
            write_safetensors(tmp, {**arrays, **extra}, {"vlp_bank": json.dumps(meta, sort_keys=True)})
    return path


def write_safetensors(path: Path, arrays: dict[str, np.ndarray], metadata: dict[str, str]) -> None:
    header: dict = {"__metadata__": metadata}
    at = 0
    for name, a in arrays.items():
        a = np.asarray(a)
        code = _ST_NAMES.get(a.dtype.str.lstrip("<>|="))
        if code is None:
            raise ValueError(f"safetensors: no dtype code for {a.dtype}")
        header[name] = {"dtype": code, "shape": list(a.shape), "data_offsets": [at, at + a.nbytes]}
        at += a.nbytes
    blob = json.dumps(header, separators=(",", ":")).encode("utf-8")
    blob += b" " * (-len(blob) % 8)  # the data starts 8-byte aligned
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for a in arrays.values():
            f.write(np.ascontiguousarray(a).astype(np.asarray(a).dtype.newbyteorder("<"), copy=False).tobytes())


def read_safetensors(path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """A safetensors file -> `({name: numpy array}, __metadata__)`, with numpy only. Every structural
    problem (short file, bad header, offsets outside the data, unknown dtype) is a VLPError naming
    the file."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise VLPError(f"{path}: not a safetensors file ({size} bytes, shorter than the 8-byte header length)")
        (n,) = struct.unpack("<Q", head)
        if n > min(size - 8, _MAX_HEADER):
            raise VLPError(f"{path}: not a safetensors file (header length {n} does not fit in {size} bytes)")
        try:
            header = json.loads(f.read(n).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise VLPError(f"{path}: safetensors header is not valid JSON ({e})") from None
        if not isinstance(header, dict):
            raise VLPError(f"{path}: safetensors header is not a JSON object")
        meta = header.pop("__metadata__", None) or {}
        data_len = size - 8 - n
        out = {}
        for name, info in header.items():
            try:
                dtype = _ST_DTYPES[info["dtype"]]
                shape = tuple(int(s) for s in info["shape"])
                begin, end = (int(v) for v in info["data_offsets"])
            except (KeyError, TypeError, ValueError):
                raise VLPError(f"{path}: tensor {name!r}: unsupported or malformed entry {info!r} "
                               f"(dtypes read here: {sorted(_ST_DTYPES)})") from None
            count = int(np.prod(shape, dtype=np.int64))
            if not 0 <= begin <= end <= data_len or end - begin != count * np.dtype(dtype).itemsize:
                raise VLPError(f"{path}: tensor {name!r}: data_offsets {[begin, end]} do not match shape {list(shape)} "
                               f"{info['dtype']} within {data_len} data bytes (truncated file?)")
            f.seek(8 + n + begin)
            a = np.fromfile(f, dtype=np.dtype(dtype).newbyteorder("<"), count=count)
            out[name] = a.astype(dtype, copy=False).reshape(shape)
    return out, meta


def _read_npz(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise VLPError(f"{path}: not a readable npz bank file ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if "metadata" not in arrays:
        raise VLPError(f"{path}: npz has no 'metadata' array (not a file written by cli.py export-bank)")
    meta_text = str(arrays.pop("metadata"))
    keys = arrays.pop("keys", None)
    if keys is None or keys.ndim != 1 or keys.dtype.kind != "U":
        raise VLPError(f"{path}: npz array 'keys' is missing or not a 1-d unicode array")
    return {**arrays, "keys": keys}, {"vlp_bank": meta_text}


def read_bank_file(path, expect_dim: int | None = None):
    """An exported bank file (`.safetensors` | `.npz`), checked -> `(emb (M, D) ndarray, keys (K,) str,
    key_rows (K,) int64, hashes (M,) str, metadata dict, targets: vlp.core.targets.BankTargets | None)` (numpy only; `vlp.core.bank.load_bank_file`
    makes the TextBank).

    expect_dim: fail unless the bank's dim is this (e.g. the adapters' text_dim). A missing,
    truncated or foreign file, or one whose arrays disagree with each other or its metadata, is a
    VLPError naming the file and what is wrong.
    """
    path = Path(path)
    kind = bank_file_kind(path)
    if not path.is_file():
        raise VLPError(f"no bank file {path}; write one with: python cli.py export-bank --work WORK --lm LM --out {path}")
    arrays, raw_meta = _read_npz(path) if kind == ".npz" else read_safetensors(path)
    try:
        meta = json.loads(raw_meta["vlp_bank"])
    except (KeyError, TypeError, json.JSONDecodeError):
        raise VLPError(f"{path}: no valid 'vlp_bank' provenance metadata (not a file written by cli.py export-bank)") from None
    for field in _META_FIELDS:
        if field not in meta:
            raise VLPError(f"{path}: bank metadata has no field {field!r}")
    if meta["format"] not in READ_FORMATS:
        raise VLPError(f"{path}: bank file format {meta['format']!r}, this version reads formats "
                       f"{', '.join(map(str, READ_FORMATS))}; re-export it")
    if meta["format"] >= 2:
        if arrays_sha256(arrays) != meta.get("arrays_sha256"):
            raise VLPError(f"{path}: the arrays' sha256 does not match the one in its metadata (corrupt, truncated or "
                           "changed bank file); re-export it with: python cli.py export-bank --work WORK --lm "
                           f"{meta.get('lm', 'LM')} --out {path}")
    else:
        get_logger(__name__).warning(f"{path}: bank file format 1 carries no checksum, so its values cannot be "
                                     "verified; re-export it (python cli.py export-bank ...) to get format 2")
    need = ("embedding", "key_rows", "text_hash") + (("keys",) if kind == ".npz" else ("key_offsets", "key_bytes"))
    for name in need:
        if name not in arrays:
            raise VLPError(f"{path}: bank file has no array {name!r}")
    emb, key_rows, text_hash = arrays["embedding"], arrays["key_rows"], arrays["text_hash"]
    if emb.ndim != 2 or str(emb.dtype) != meta["dtype"] or emb.shape[1] != meta["dim"]:
        raise VLPError(f"{path}: 'embedding' is {emb.dtype} {list(emb.shape)}, the metadata says {meta['dtype']} (M, {meta['dim']})")
    if expect_dim is not None and emb.shape[1] != expect_dim:
        raise VLPError(f"{path}: bank of lm {meta['lm']!r} has dim {emb.shape[1]} but {expect_dim} is expected (the adapters' text_dim)")
    if kind == ".npz":
        keys = arrays["keys"]
    else:
        offsets, blob = arrays["key_offsets"], arrays["key_bytes"]
        if offsets.ndim != 1 or len(offsets) != len(key_rows) + 1 or offsets[0] != 0 or offsets[-1] != len(blob) \
                or (np.diff(offsets) < 0).any():
            raise VLPError(f"{path}: 'key_offsets' do not index 'key_bytes' for {len(key_rows)} keys")
        data = blob.tobytes()
        try:
            keys = np.array([data[a:b].decode("utf-8") for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist())], dtype=str)
        except UnicodeDecodeError:
            raise VLPError(f"{path}: 'key_bytes' is not UTF-8") from None
        if not len(keys):
            keys = np.zeros(0, dtype="<U1")
    if key_rows.ndim != 1 or len(keys) != len(key_rows) or (len(key_rows) and (key_rows.min() < 0 or key_rows.max() >= len(emb))):
        raise VLPError(f"{path}: {len(keys)} keys, {len(key_rows)} key_rows: rows must be one per key and in [0, {len(emb)})")
    if text_hash.shape != (len(emb), 64):
        raise VLPError(f"{path}: 'text_hash' is {list(text_hash.shape)}, expected [{len(emb)}, 64]")
    n_bad = count_nonfinite_rows(emb)
    if n_bad:
        raise VLPError(f"{path}: {n_bad} embedding row(s) hold NaN or inf (damaged file); re-export it")
    hashes = np.ascontiguousarray(text_hash).view("S64").ravel().astype("U64")  # (M,) hex strings
    targets = BankTargets.from_arrays(arrays, meta["targets"], path) if meta.get("targets") else None
    return emb, keys, key_rows.astype(np.int64, copy=False), hashes, meta, targets


def export_metadata(manifest: dict, manifest_path, split: str, variant: str) -> dict:
    """Provenance of a bank exported from a cache: `manifest` (the cache manifest the bank was
    loaded with, `TextBank.manifest`) gives the LM and key; the file at `manifest_path` its sha256."""
    return {"lm": manifest["lm"], "variant": variant, "split": split,
            "source_manifest_sha256": sha256_file(manifest_path), "cache_key": manifest.get("cache_key"),
            "software": manifest.get("software"), "pooling": manifest.get("pooling"),
            "normalize": manifest.get("normalize")}


__all__ = ["BANK_FILE_FORMAT", "READ_FORMATS", "SUFFIXES", "arrays_sha256", "bank_arrays", "bank_file_kind", "count_nonfinite_rows", "export_metadata",
           "read_bank_file", "read_safetensors", "save_bank_file"]
