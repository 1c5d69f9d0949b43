"""Every Parquet file is written with page CRCs and read with them checked: through vlp/fileio.py only."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from vlp.core.errors import VLPError
from vlp.core.fileio import parquet_file, read_parquet, verify_parquet_pages, write_parquet

REPO = Path(__file__).resolve().parents[1]
RAW = re.compile(r"\bpq\.|pyarrow\.parquet|\bParquetWriter\(|\bParquetFile\(")


def test_nobody_calls_pyarrow_parquet_but_the_core_helpers():
    """A raw pq.write_table / read_table / ParquetWriter elsewhere would write pages without CRCs or
    read them unchecked (tests may: they craft and damage files)."""
    offenders = []
    for p in sorted([REPO / "cli.py", *REPO.glob("vlp/**/*.py"), *REPO.glob("data/**/*.py"),
                     *REPO.glob("pipeline/**/*.py"), *REPO.glob("bench/*.py"), *REPO.glob("scripts/*.py")]):
        if p == REPO / "vlp" / "fileio.py" or p.name == "fileio.py" and p.parent.name == "core":
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if RAW.search(code) and "integrity-baseline" not in line:  # bench/bench_integrity.py's unchecked read
                offenders.append(f"{p.relative_to(REPO)}:{i}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def _flip_in_page(path: Path, column: int = 0, n: int = 16) -> None:
    c = pq.ParquetFile(path).metadata.row_group(0).column(column)
    at = (c.dictionary_page_offset or c.data_page_offset) + c.total_compressed_size // 2
    b = bytearray(path.read_bytes())
    for i in range(at, at + n):
        b[i] ^= 0xFF
    path.write_bytes(bytes(b))


def test_pages_carry_crcs_and_a_flipped_byte_is_refused_naming_the_file(tmp_path):
    p = tmp_path / "t.parquet"
    t = pa.table({"x": np.arange(50_000, dtype=np.float64), "s": [f"v{i % 97}" for i in range(50_000)]})
    write_parquet(p, t)
    assert read_parquet(p).equals(t) and verify_parquet_pages(p) == 50_000
    assert parquet_file(p).read().equals(t)
    _flip_in_page(p)
    try:  # unchecked, pyarrow returns wrong values (the versions before 27) or fails on a page it cannot decode (27.0)
        assert pq.read_table(p).column("x").to_numpy().sum() != t.column("x").to_numpy().sum()
    except OSError as e:
        assert "CRC" not in str(e) and str(p) not in str(e)  # and then says neither what nor which file
    for read in (lambda: read_parquet(p, fix="rebuild it"), lambda: verify_parquet_pages(p, fix="rebuild it")):
        with pytest.raises(VLPError) as e:
            read()
        assert str(e.value).startswith(f"{p}: damaged Parquet file: a page's CRC does not match")
        assert str(e.value).endswith("; rebuild it") and "\n" not in str(e.value)


def test_a_file_written_before_page_crcs_still_reads(tmp_path):
    p = tmp_path / "old.parquet"
    t = pa.table({"x": np.arange(1000, dtype=np.int64)})
    pq.write_table(t, p)  # no page checksums
    assert read_parquet(p).equals(t) and verify_parquet_pages(p) == 1000
