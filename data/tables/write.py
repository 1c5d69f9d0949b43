"""Writing one table: Parquet, atomically, with the build's fingerprint in its schema metadata."""
from __future__ import annotations

from pathlib import Path

from data.io import sha256_file, write_parquet_atomic


def _stats_columns(table) -> list[str]:
    """Columns to write Parquet min/max statistics for: all but float columns holding NaN.

    Parquet statistics leave NaN out, and DuckDB (2.0.1) then folds `isnan(vx)` to false from
    the row group's min/max: without statistics on those columns, SQL sees the NaNs."""
    import pyarrow as pa
    import pyarrow.compute as pc

    out = []
    for name, col in zip(table.column_names, table.columns):
        if pa.types.is_floating(col.type) and len(col) and pc.any(pc.is_nan(col)).as_py():
            continue
        out.append(name)
    return out


def write_table(out: Path, name: str, t, fp: str) -> dict:
    path = out / f"{name}.parquet"
    md = dict(t.schema.metadata or {})
    md[b"vlp_fingerprint"] = fp.encode()
    t = t.replace_schema_metadata(md)
    write_parquet_atomic(path, t, row_group_size=1 << 17, write_statistics=_stats_columns(t))
    nan_v = int(pc_nan_count(t.column("vx"))) if name == "agents" else None
    return {"file": path.name, "rows": t.num_rows, "sha256": sha256_file(path), "nan_velocity": nan_v}


def pc_nan_count(col) -> int:
    import pyarrow.compute as pc

    return int(pc.sum(pc.is_nan(col).cast("int64")).as_py() or 0) if len(col) else 0
