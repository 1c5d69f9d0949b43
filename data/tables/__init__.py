"""Derived per-sample tables from a nuScenes-format dataroot: samples, agents, lanes, cameras.

`ensure_tables(dataroot, version, work)` builds `WORK/tables/*.parquet` when they are missing
or stale and is a no-op otherwise; `WORK/tables/manifest.json` is written last and is the
commit marker. Staleness is a content fingerprint: sha256 of every input file (the 13 JSON
tables, vlp_splits.json, the map expansion files, the official split lists when used) plus
the build config and `FORMAT_VERSION` (bump it by hand when the tables' meaning changes).
No file times go into the key.

Frames and rules (docs/contracts.md):
- Geometry is in the sample's current ego frame: the ego pose of its LIDAR_TOP keyframe
  (x forward, y left, z up, metres).
- Ego future: the ego poses of the next 6 keyframes via `sample.next`; mask 0 past the scene end.
- Command: VAD's rule on the last valid future point (y >= 2 left, y <= -2 right, else
  straight; no valid point -> straight); command_id in VAD's order (0 right, 1 left, 2 straight).
- Ego motion, past only (data/ego_status.py has the exact rules): `ego_status` (vx, vy, ax, ay,
  yaw_rate, speed), `can_bus` (speed, ax, ay, yaw_rate, dx, dy, dyaw, vx, vy), `ego_status_valid`,
  `ego_hist_traj`/`ego_hist_mask` (previous 4 keyframes in the current ego frame) from the
  keyframe's ego pose and earlier ones of its scene: previous keyframes and LIDAR_TOP sweeps
  (velocity from the latest pose >= `status_min_gap` back and at most `max_time_diff` back;
  values 0 and `ego_status_valid` false where none exists).
- LIDAR_TOP: `lidar_filename` (relative to the dataroot) and `lidar2ego` (row-major 4x4, the
  LIDAR_TOP calibrated sensor: lidar frame -> the current ego frame, which is the ego pose at
  the lidar keyframe's own timestamp).
- Agents: box centre and yaw in the current ego frame; velocity by the devkit's
  `box_velocity` (centred difference over prev/next annotation, `max_time_diff` 1.5 s,
  doubled for the centred case, one-sided at a chain end, NaN when neither or the gap is too
  long), rotated into the ego frame; the future: `sample_annotation.next` chain, 6 steps,
  positions and yaw in the current ego frame, a step valid only while the chain's
  annotation lies on the k-th next keyframe of the same scene (a gap ends the future);
  `in_range` (`vlp.core.contracts.in_range`): the box centre inside the build's range, edges included,
  with at least one lidar or radar point.
- Lanes: dividers (road_divider, lane_divider), ped crossings (closed outline) and road
  boundaries (rings of the union of road_segment and lane polygons) as polylines clipped to
  the build's range (`TablesConfig.x_range/y_range`, recorded in the manifest; default VAD's:
  x in [-30, 30], y in [-15, 15]); a clipped element that falls apart into
  several pieces gives one row per piece (element_token `<token>`, `<token>#1`, ...).
- Cameras: 6 views; cam2ego maps camera coordinates into the sample's current ego frame via
  the ego pose at the camera's own timestamp (ego motion between camera and lidar included).
"""
from __future__ import annotations

# The package's modules, one job each: config (format version, names, TablesConfig), manifest
# (fingerprint, status, load), build (build_tables, ensure_tables), write (one table), workers (the agents worker process),
# log (warnings and stage times), samples, agents, cameras, lanes (one table each).
from data.tables.config import (  # noqa: F401
    COMMANDS,
    FORMAT_VERSION,
    TABLE_NAMES,
    TablesConfig,
)
from data.tables.manifest import (  # noqa: F401
    built_range,
    input_fingerprint,
    load_table,
    read_manifest,
    tables_range,
    tables_status,
)
from data.tables.build import (  # noqa: F401
    build_tables,
    ensure_tables,
)
from data.tables.write import (  # noqa: F401
    pc_nan_count,
)
from data.tables.workers import (  # noqa: F401
    PARALLEL_MIN_BYTES,
)
from data.tables.samples import (  # noqa: F401
    command_ids,
)
from data.tables.agents import (  # noqa: F401
    AGENT_TABLES,
    box_velocity_global,
)
from data.tables.lanes import (  # noqa: F401
    map_elements,
)
