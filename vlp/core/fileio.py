"""The file primitives of the core: atomic replace, sha256, verified reads, and the one Parquet reader/writer.

`data/io.py` re-exports the writers and sha256, so there is one home for each. Standard library
at import (pyarrow is imported by the Parquet functions).

Atomic writes: write `x.tmp-<pid>` in the same folder, then `os.replace`. A crash leaves at most
a stray temp file, never a half-written artifact under the final name. Readers never look at
`*.tmp-*` files.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path
from typing import Any, Iterator

from vlp.core.errors import VLPError


def _tmp_path(path: Path) -> Path:
    return path.with_name(f"{path.name}.tmp-{os.getpid()}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp path next to `path`; on success it replaces `path` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        yield tmp
        if tmp.exists():
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=indent, sort_keys=False) + "\n").encode())


def write_parquet_atomic(path: str | os.PathLike, table, **kwargs) -> None:
    """Write a pyarrow Table to Parquet atomically (zstd by default, page CRCs on): `write_parquet`."""
    write_parquet(path, table, **kwargs)
# ----------------------------------------------------------------------------- verified reads
#
# Every file the toolkit reads back is checked where its bytes are used (docs/reliability.md,
# "What is checked where"): a file whose manifest records its sha256 is hashed in full on its first
# use in a process (`verify_sha256_once`; the memo lives in this process only, so a new process
# hashes again and bit rot between runs is seen), and every Parquet page carries a CRC that
# each read checks (`read_parquet`, `parquet_file`).

_VERIFIED: set = set()  # (resolved path, size, mtime_ns, sha256) hashed in this process


def verify_sha256_once(path: str | os.PathLike, expected: str | None, fix: str, what: str = "file",
                       remember: bool = True) -> bool:
    """Raise VLPError unless `path`'s sha256 is `expected` (hashed once per process per file state).

    `fix` names the command that repairs it (in the message); `what` what the file is. A missing
    `expected` is an error too (a manifest that records none cannot vouch for the file).
    `remember=False` hashes every time (a reader whose later reads check nothing: DuckDB).
    -> True when it was hashed now, False when this process had verified it already."""
    p = Path(path)
    if not expected or not isinstance(expected, str):
        raise VLPError(f"{p}: its manifest records no sha256 for this {what}, so it cannot be verified; {fix}")
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise VLPError(f"{p}: {what} missing; {fix}") from None
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns, expected)
    if remember and key in _VERIFIED:
        return False
    if sha256_file(p) != expected:
        raise VLPError(f"{p}: sha256 does not match its manifest's (corrupt, truncated or replaced {what}); {fix}")
    _VERIFIED.add(key)
    return True


def forget_verified() -> None:
    """Drop this process's memo of verified files (tests; a long-lived process that wants a re-check)."""
    _VERIFIED.clear()


# ----------------------------------------------------------------------------- Parquet
#
# The one place the toolkit calls pyarrow.parquet (tests/test_parquet_io.py flags any other):
# written with a CRC32 in every page header (`write_page_checksum`), read with the CRCs checked
# (`page_checksum_verification`), so a changed byte in a page is an error, not a wrong value. A
# file written before page checksums has none and reads as before. The footer (schema, offsets,
# statistics) carries no CRC; the manifests' sha256 covers it. DuckDB (2.0.1) does not check page
# CRCs, so `sql` checks the files before its query (pipeline/sql.py).

PARQUET_CRC_ERROR = "CRC checksum verification failed"  # pyarrow's OSError text for a bad page


def _parquet_damage(path, e: Exception, fix: str | None) -> VLPError:
    return VLPError(f"{path}: damaged Parquet file: a page's CRC does not match its bytes (changed on disk after "
                    f"it was written){'; ' + fix if fix else ''}")


def is_crc_error(e: BaseException) -> bool:
    return PARQUET_CRC_ERROR in str(e) or "verify page integrity" in str(e)


def write_parquet(path: str | os.PathLike, table, **kwargs) -> None:
    """A pyarrow Table -> Parquet at `path`, atomically (temp + os.replace), zstd, page CRCs on."""
    import pyarrow.parquet as pq

    kwargs.setdefault("compression", "zstd")
    kwargs["write_page_checksum"] = True
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, **kwargs)


def parquet_writer(where, schema, **kwargs):
    """`pyarrow.parquet.ParquetWriter` with page CRCs on (the caller makes it atomic)."""
    import pyarrow.parquet as pq

    kwargs["write_page_checksum"] = True
    return pq.ParquetWriter(where, schema, **kwargs)


def read_parquet(path: str | os.PathLike, columns=None, fix: str | None = None, **kwargs):
    """Parquet -> pyarrow Table with every page's CRC checked; a bad page is a VLPError naming the
    file (and `fix`). Other errors (a missing column, an unreadable footer) are pyarrow's, as before."""
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns, page_checksum_verification=True, **kwargs)
    except OSError as e:
        if is_crc_error(e):
            raise _parquet_damage(path, e, fix) from None
        raise


def parquet_file(path: str | os.PathLike):
    """`pyarrow.parquet.ParquetFile` whose reads check page CRCs (metadata and schema are the footer's)."""
    import pyarrow.parquet as pq

    return pq.ParquetFile(path, page_checksum_verification=True)


def read_parquet_schema(path: str | os.PathLike):
    """The Arrow schema in a Parquet footer (no page is read)."""
    import pyarrow.parquet as pq

    return pq.read_schema(path)


def read_parquet_metadata(path: str | os.PathLike):
    """The Parquet footer's FileMetaData (no page is read)."""
    import pyarrow.parquet as pq

    return pq.read_metadata(path)


def verify_parquet_pages(path: str | os.PathLike, fix: str | None = None) -> int:
    """Read every page of `path` with its CRC checked (decoding one row group at a time, nothing kept);
    a bad page, or a page header or footer that does not decode, is a VLPError naming the file.
    -> rows read. For files no manifest vouches for."""
    import pyarrow as pa

    n = 0
    try:
        f = parquet_file(path)
        for i in range(f.metadata.num_row_groups):
            n += f.read_row_group(i).num_rows
    except (OSError, pa.ArrowException) as e:
        if isinstance(e, OSError) and is_crc_error(e):
            raise _parquet_damage(path, e, fix) from None
        if isinstance(e, (FileNotFoundError, PermissionError)):
            raise
        why = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise VLPError(f"{path}: damaged Parquet file ({why}){'; ' + fix if fix else ''}") from None
    return n
