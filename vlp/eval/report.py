"""Plain-text result tables, the one layout of `evaluate`'s and the occupancy metrics' printed tables."""
from __future__ import annotations


def align_columns(head: list[str], lines: list[list[str]]) -> str:
    """`head` and `lines` as aligned text columns (the first left-aligned, the rest right-aligned),
    with a rule of dashes under the head."""
    widths = [max(len(str(x)) for x in col) for col in zip(head, *lines)]
    fmt = lambda row: "  ".join(str(x).ljust(w) if i == 0 else str(x).rjust(w) for i, (x, w) in enumerate(zip(row, widths)))
    return "\n".join([fmt(head), "  ".join("-" * w for w in widths), *(fmt(r) for r in lines)])
