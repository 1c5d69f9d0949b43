"""Vectorised text pieces over Arrow string arrays: numbers rounded to 0.1 m and 1 degree, joins,
column access with one-line errors, and the trajectory phrase ("moves ...", "static", "future unknown")."""
from __future__ import annotations

import numpy as np

from vlp.core.errors import VLPError


def to_tenths(v) -> np.ndarray:
    """Round to 0.1 half away from zero -> int64 tenths (NaN must be excluded by the caller)."""
    v = np.asarray(v, dtype=np.float64)
    return (np.sign(v) * np.floor(np.abs(v) * 10.0 + 0.5)).astype(np.int64)


def fmt_tenths(t: np.ndarray):
    """int64 tenths -> pyarrow strings '-12.3', '0.0' (never '-0.0')."""
    import pyarrow as pa
    import pyarrow.compute as pc

    t = np.asarray(t, dtype=np.int64)
    a = np.abs(t)
    sign = pc.if_else(pa.array(t < 0), "-", "")
    return pc.binary_join_element_wise(
        sign, pc.cast(pa.array(a // 10), pa.string()), ".", pc.cast(pa.array(a % 10), pa.string()), ""
    )


def fmt1(v) -> "pa.Array":
    """Floats -> strings rounded to 0.1 ('4.2', '-3.1')."""
    return fmt_tenths(to_tenths(v))


def fmt_deg(yaw_rad) -> "pa.Array":
    """Heading in radians -> whole degrees in [-179, 180] as strings."""
    import pyarrow as pa
    import pyarrow.compute as pc

    d = np.degrees(np.asarray(yaw_rad, dtype=np.float64))
    d = (np.sign(d) * np.floor(np.abs(d) + 0.5)).astype(np.int64)
    d = (d + 179) % 360 - 179
    return pc.cast(pa.array(d), pa.string())


def index_of(values, keys) -> np.ndarray:
    """Position of each string of `values` in `keys` (-1 when absent), with a Python dict.

    (Used instead of pc.is_in / pc.index_in, which crashed intermittently on large string
    arrays with pyarrow 26.0.1.)"""
    pos = {k: i for i, k in enumerate(keys.to_pylist() if hasattr(keys, "to_pylist") else keys)}
    vals = values.to_pylist() if hasattr(values, "to_pylist") else values
    return np.fromiter((pos.get(v, -1) for v in vals), dtype=np.int64, count=len(vals))


def keep_rows(table, mask: np.ndarray):
    """Rows of `table` where `mask` is true, in order (by `take`: Table.filter crashed
    intermittently on the nested fixed-size-list columns with pyarrow 26.0.1)."""
    import pyarrow as pa

    return table.take(pa.array(np.flatnonzero(np.asarray(mask, dtype=bool)), pa.int64()))


def join_strings(*parts, sep=""):
    """Element-wise concatenation of string arrays / scalars (no nulls: an omitted part is '').

    (pyarrow's null_handling='skip' is avoided: it drops rows whose inputs are all null.)"""
    import pyarrow.compute as pc

    return pc.binary_join_element_wise(*parts, sep)


def xy_strings(xt: np.ndarray, yt: np.ndarray):
    """tenths -> 'x,y' strings."""
    return join_strings(fmt_tenths(xt), ",", fmt_tenths(yt))


def fixed_array(col, shape: tuple) -> np.ndarray:
    """A (nested) fixed_size_list column -> float64 array (N, *shape)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    n = len(arr)
    while pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        arr = pc.list_flatten(arr)
    out = arr.to_numpy(zero_copy_only=False)
    size = int(np.prod(shape))
    if out.size != n * size:
        raise VLPError(f"column of type {col.type} holds {out.size} values for {n} rows, expected {size} each")
    return out.astype(np.float64 if out.dtype != bool else bool).reshape((n,) + shape)


def str_column(table, name: str):
    import pyarrow as pa

    col = table.column(name)
    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_dictionary(col.type):
        col = col.dictionary_decode()
    return col.cast(pa.string())


def require_columns(table, name: str, columns: list[str]) -> None:
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise VLPError(f"table {name}: missing column(s) {', '.join(missing)} (rebuild it with `cli.py build-tables`)")


def check_finite(table_name: str, tokens, field_name: str, values: np.ndarray) -> None:
    bad = ~np.isfinite(values)
    if bad.ndim > 1:  # (N, ...) -> (N,); also for N = 0 (a dataset without annotations)
        bad = bad.any(axis=tuple(range(1, bad.ndim)))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise VLPError(f"table {table_name}: {int(bad.sum())} row(s) with non-finite {field_name}, "
                       f"first token {tokens[i]}")


def traj_phrase(off_x: np.ndarray, off_y: np.ndarray, mask: np.ndarray, steps=None, lead: str = ","):
    """Offsets in tenths (N, S) + validity (N, S) -> ', moves ...' / ', static' / ', future unknown'
    (`lead` before the phrase: ',' or '' for the compact foreground template).

    `steps` selects a subset of the S steps (e.g. (1, 3, 5) for 1 s steps)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if steps is not None:
        off_x, off_y, mask = off_x[:, steps], off_y[:, steps], mask[:, steps]
    n, s = mask.shape
    any_valid = mask.any(axis=1)
    # index of the last valid step (-1 when none); steps after it are left out
    last = np.where(any_valid, s - 1 - np.argmax(mask[:, ::-1], axis=1), -1)
    static = any_valid & ~(mask & ((off_x != 0) | (off_y != 0))).any(axis=1)
    pts = []
    for k in range(s):  # ' x,y' for a valid step, ' ?' for an invalid one before the last valid, else ''
        p = join_strings(const_strings(" ", n), xy_strings(off_x[:, k], off_y[:, k]), sep="")
        p = pc.if_else(pa.array(mask[:, k]), p, " ?")
        pts.append(pc.if_else(pa.array(k <= last), p, ""))
    head = f"{lead} moves each 1 s" if steps is not None else f"{lead} moves"
    out = join_strings(const_strings(head, n), *pts, sep="")
    out = pc.if_else(pa.array(static), f"{lead} static", out)
    return pc.if_else(pa.array(any_valid), out, f"{lead} future unknown")


def const_strings(s: str, n: int):
    import pyarrow as pa

    return pa.array([s], pa.string()).take(np.zeros(n, dtype=np.int64))
