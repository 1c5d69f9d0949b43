"""The tables' format version, names and build config (`TablesConfig`), and small shared helpers."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlp.core.contracts import AGENT_X_RANGE_M, AGENT_Y_RANGE_M, COMMANDS  # noqa: F401  (COMMANDS: index = command_id)


FORMAT_VERSION = 3  # bump by hand when the tables' content or meaning changes
TABLE_NAMES: tuple[str, ...] = ("samples", "agents", "lanes", "cameras")


@dataclass
class TablesConfig:
    fut_steps: int = 6                     # future keyframes (3 s at 2 Hz)
    x_range: tuple = AGENT_X_RANGE_M       # m, ego frame, forward: agents' in_range, lanes clipped (vlp/core/contracts.py)
    y_range: tuple = AGENT_Y_RANGE_M       # m, ego frame, left
    max_time_diff: float = 1.5             # s, devkit box_velocity (doubled for centred differences)
    command_threshold: float = 2.0         # m, |y| of the last valid future point for left/right
    hist_steps: int = 4                    # previous keyframes in ego_hist_traj (2 s at 2 Hz)
    status_min_gap: float = 0.1            # s, the past pose a velocity is taken from lies at least this far back
    boundary_chunk: int = 64               # vertices per piece of a boundary ring (clip speed only)


def fixed_list_array(values: np.ndarray, *shape: int):
    """numpy `(N, *shape)` -> nested Arrow fixed_size_list (DuckDB FLOAT[a][b] ...)."""
    import pyarrow as pa

    arr = pa.array(np.ascontiguousarray(values).reshape(-1))
    for n in reversed(shape):
        arr = pa.FixedSizeListArray.from_arrays(arr, n)
    return arr


def tables_dir(work: str | os.PathLike) -> Path:
    return Path(work) / "tables"


def build_command(work: Any, dataroot: Any = None, version: str | None = None) -> str:
    d = dataroot if dataroot is not None else "DATAROOT"
    v = f" --version {version}" if version else ""
    return f"python cli.py build-tables --dataroot {d}{v} --work {work}"
