"""The file primitives of the core: atomic replace, sha256, verified reads, the one Parquet
reader/writer, the output-path checks and the one-writer lock.

`data/io.py` re-exports the writers and sha256, so there is one home for each. Standard library
at import (pyarrow is imported by the Parquet functions).

Atomic writes: write `x.tmp-<pid>` in the same folder, then `os.replace`. A crash leaves at most
a stray temp file, never a half-written artifact under the final name. Readers never look at
`*.tmp-*` files.

Nothing that exists is destroyed by an output: `atomic_path` (so every writer built on it) refuses
a path that exists and is not a regular file — a device (`/dev/full`, `/dev/null`), a named pipe,
a symbolic link (its target would stay as it is and the link would become a file), a folder — with
one line naming it. Writing to such a thing on purpose goes through stdout (`sql --out -`, then
`> /dev/null`, `| tee fifo`, ...): the shell, not the toolkit, opens it.

One writer: `writer_lock(folder)` holds an exclusive `fcntl.flock` on `folder/.vlp-lock` (the kernel
releases it when the process exits, however it exits), so a second `train` into the same RUN, or a
second build into the same WORK, is refused at once with the pid of the first.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import stat
from pathlib import Path
from typing import Any, Callable, Iterator

from vlp.core.errors import VLPError

STDOUT = "-"  # `--out -`: the result goes to stdout (the explicit way to write to a pipe or a device)


def _tmp_path(path: Path) -> Path:
    return path.with_name(f"{path.name}.tmp-{os.getpid()}")


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a named pipe"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def check_output_file(path: str | os.PathLike, option: str = "output") -> Path:
    """`path` as a file to (re)write: new, or an existing regular file (not a link). Anything else
    that exists (a device, a named pipe, a symbolic link, a folder, a socket) is refused with one
    line naming it, so writing the output can never replace it. An empty path is refused too."""
    if str(path) == "":
        raise VLPError(f"{option}: an empty path; give a file name")
    p = Path(path)
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        return p
    except NotADirectoryError:
        raise VLPError(f"{option} {p}: a folder on its path is a file") from None
    if stat.S_ISREG(st.st_mode):
        return p
    what = _kind(st.st_mode)
    extra = ""
    if stat.S_ISLNK(st.st_mode):
        extra = f" (to {os.readlink(p)}); give the target's own path, or remove the link"
    elif stat.S_ISDIR(st.st_mode):
        extra = "; give a file name inside it"
    else:
        extra = "; to write into it on purpose, write to stdout (`--out -` where the command has it) and redirect"
    raise VLPError(f"{option} {p} exists and is {what}, not a regular file: refused, so that writing it cannot "
                   f"replace it{extra}")


def check_output_folder(path: str | os.PathLike, option: str = "--out") -> Path:
    """`path` as a folder to write into: new, or an existing folder (a link to a folder is that folder).
    A file, a device, a pipe, a dangling link or an empty path is refused with one line."""
    if str(path).strip() == "":
        raise VLPError(f"{option}: an empty path; give a folder (an empty --out would write into the current folder)")
    p = Path(path)
    if os.path.lexists(p) and not p.is_dir():
        try:
            what = _kind(os.stat(p).st_mode)
        except OSError:
            what = "a dangling symbolic link"
        if what == "not a regular file":
            what = "a file"
        raise VLPError(f"{option} {p} exists and is {what}, not a folder; give a folder (new or existing)")
    return p


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp path next to `path`; on success it replaces `path` atomically. `path` must be
    new or a regular file (`check_output_file`): nothing else is ever replaced."""
    path = check_output_file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        yield tmp
        if tmp.exists():
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        check_output_file(path)  # still so (it may have been replaced while we wrote)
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


# ----------------------------------------------------------------------------- one writer

LOCK_NAME = ".vlp-lock"
INPUTS_LOCK_NAME = ".vlp-inputs-lock"  # the experiment runner's: one experiment at a time prepares a WORK's inputs
_held: dict[str, list] = {}  # resolved lock path -> [fd, depth]: re-entrant within one process


@contextlib.contextmanager
def writer_lock(folder: str | os.PathLike, what: str = "folder", hint: str = "", name: str = LOCK_NAME,
                wait: Callable[[str], None] | None = None) -> Iterator[Path]:
    """Hold the one-writer lock of `folder` (created if needed): an exclusive, non-blocking
    `fcntl.flock` on `folder/<name>` (`.vlp-lock`), which records the holder's pid. A second process is
    refused at once: VLPError '<what> <folder> is being written by pid N (<its command>); <hint>'; with
    `wait` (a logger) it is told 'waiting for <what> <folder>: held by pid N (...)' instead and blocks until
    the holder is done (the experiment runner: two experiments on one WORK prepare its inputs in turn, under
    a lock of their own, `INPUTS_LOCK_NAME`, since the commands they run take `.vlp-lock`). Re-entrant in
    one process (build-prompts runs build-tables under the same lock). The kernel drops the lock when
    the process ends, even on kill -9, so a stale lock file never blocks anyone. A folder this call
    created that holds nothing but the lock at the end is removed (a command that failed early leaves
    no empty RUN behind)."""
    import fcntl

    folder = Path(folder)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / name
    key = str(lock.resolve())
    if key in _held:
        _held[key][1] += 1
        try:
            yield lock
        finally:
            _held[key][1] -= 1
        return
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        holder = _read_holder(fd)
        if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            os.close(fd)
            raise
        if wait is None:
            os.close(fd)
            raise VLPError(f"{what} {folder} is being written by {holder}; wait for it to finish (or stop it)"
                           f"{'; ' + hint if hint else ''}") from None
        wait(f"waiting for {what} {folder}: held by {holder}")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)  # blocks until the holder is done (or dies)
        except BaseException:
            os.close(fd)
            raise
    try:
        import sys

        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {' '.join(sys.argv)[:400]}\n".encode(), 0)
        _held[key] = [fd, 1]
        yield lock
    finally:
        _held.pop(key, None)
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        if created:  # a command that failed before writing anything leaves no folder behind
            with contextlib.suppress(OSError):
                if [p.name for p in folder.iterdir()] == [lock.name]:
                    lock.unlink()
                    folder.rmdir()
        os.close(fd)  # releases the flock


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 512, 0).decode(errors="replace").strip()
    except OSError:
        text = ""
    pid, _, cmd = text.partition(" ")
    if not pid.isdigit():
        return "another process"
    return f"pid {pid}" + (f" ({cmd})" if cmd else "")
