"""The contracts that several parts of the toolkit share, each defined once here and imported.

Only the standard library (numpy inside the array predicates): the prompt builder (`pipeline/`), the tables (`data/`), the dataset
(`vlp/model/data.py`), the metrics and the plots all import these names, and so can a host codebase
(VAD, UniAD) that uses the core alone. A second literal copy of any of them is a bug waiting for
the first edit; `tests/test_contracts.py` greps the tree for copies.

- **Prompt keys**: `<paradigm>/<kind>/<variant>/<token>` (docs/contracts.md), e.g.
  `alp/fg/full/<sample_annotation token>`, `slp/ego/no-traj/<sample token>`.
- **Variants**: which prompt fields a text holds (`full` or one field group dropped).
- **Which agents get prompts** and the **range** they are taken from: `in_range`, `gets_prompt`,
  `check_grid_within_tables`; the default range `AGENT_X_RANGE_M` / `AGENT_Y_RANGE_M`.
- **The ego box**: nuScenes' Renault Zoe footprint as ST-P3 / VAD use it, placed in our ego frame.
"""
from __future__ import annotations

import math

from vlp.core.errors import VLPError

# ------------------------------------------------------------------ prompt keys
PARADIGMS = ("alp", "slp")
PROMPT_KINDS = (("alp", "ego"), ("alp", "fg"), ("alp", "lane"), ("slp", "ego"))  # build order
VARIANTS = ("full", "no-label", "no-bbox", "no-traj", "no-command")


def prompt_key(paradigm: str, kind: str, variant: str, token: str) -> str:
    """The lookup key of a prompt: `<paradigm>/<kind>/<variant>/<token>`."""
    return f"{paradigm}/{kind}/{variant}/{token}"


def parse_prompt_key(key: str) -> tuple[str, str, str, str]:
    """`prompt_key`'s inverse -> (paradigm, kind, variant, token). The token may hold `/`
    (lane tokens are `<sample_token>/<element_token>`)."""
    parts = key.split("/", 3)
    if len(parts) != 4 or (parts[0], parts[1]) not in PROMPT_KINDS or parts[2] not in VARIANTS:
        raise VLPError(f"not a prompt key: {key!r} (expected <paradigm>/<kind>/<variant>/<token> with "
                       f"paradigm/kind one of {['/'.join(k) for k in PROMPT_KINDS]} and variant one of {list(VARIANTS)})")
    return parts[0], parts[1], parts[2], parts[3]


# ------------------------------------------------------------------ driving commands
# index = the samples table's `command_id` = the planner's trajectory head (VAD's order)
COMMANDS = ("right", "left", "straight")


# ------------------------------------------------------------------ which agents get prompts
# The range (ego frame, metres) the derived tables are built over: an agent is `in_range` when its
# box centre lies inside it (edges included) and at least one lidar or radar point hits it; the
# lanes are clipped to it. VAD's perception range, and the default of the model's BEV grid. The
# tables record the range they were built with in WORK/tables/manifest.json (`config.x_range`,
# `config.y_range`); `build-tables` / `build-prompts` take `--x-range=A,B --y-range=A,B`.
AGENT_X_RANGE_M = (-30.0, 30.0)  # forward
AGENT_Y_RANGE_M = (-15.0, 15.0)  # left


def in_box(x, y, x_range, y_range):
    """Bool array: points (x, y) inside the axis-aligned range box, edges included."""
    import numpy as np

    x, y = np.asarray(x), np.asarray(y)
    return (x >= x_range[0]) & (x <= x_range[1]) & (y >= y_range[0]) & (y <= y_range[1])


def visible(n_points):
    """Bool array: the agents a sensor saw, at least one lidar or radar point (`n_points` = num_lidar_pts +
    num_radar_pts). One rule for the agents that get ALP prompts (`in_range`) and the agents perception is
    scored on (`vlp/eval/occupancy.py`: visible-agent AP / IoU, centre-distance AP)."""
    import numpy as np

    return np.asarray(n_points) > 0


def in_range(x, y, n_points, x_range=AGENT_X_RANGE_M, y_range=AGENT_Y_RANGE_M):
    """The agents table's `in_range` column: box centre inside the range box and `visible` (at least one
    lidar or radar point; `n_points` = num_lidar_pts + num_radar_pts)."""
    return in_box(x, y, x_range, y_range) & visible(n_points)


def gets_prompt(label, in_range_):
    """Bool array: the agents rows that get an ALP foreground prompt (and an ALP term in training):
    `in_range` and a detection label (a non-empty `label`; None counts as none)."""
    import numpy as np

    lab = np.asarray(label)
    if lab.dtype.kind in "US":
        has = lab != ""
    else:
        has = np.fromiter((bool(v) for v in lab.ravel()), bool, lab.size).reshape(lab.shape)
    r = np.asarray(in_range_)
    if r.dtype == object:
        r = np.fromiter((bool(v) for v in r.ravel()), bool, r.size).reshape(r.shape)
    return has & r.astype(bool)


def check_grid_within_tables(grid_x, grid_y, tables_x, tables_y, manifest: str) -> None:
    """A model grid may be smaller than the tables' range (the dataset then keeps the agents inside
    the grid), never larger: agents and lanes beyond the tables' range have no rows and no prompts.
    Raises VLPError naming both ranges and the command that widens the tables."""
    gx, gy = tuple(map(float, grid_x)), tuple(map(float, grid_y))
    tx, ty = tuple(map(float, tables_x)), tuple(map(float, tables_y))
    if gx[0] >= tx[0] and gx[1] <= tx[1] and gy[0] >= ty[0] and gy[1] <= ty[1]:
        return

    wx, wy = (min(gx[0], tx[0]), max(gx[1], tx[1])), (min(gy[0], ty[0]), max(gy[1], ty[1]))
    raise VLPError(
        f"model grid x_range {list(gx)} y_range {list(gy)} reaches beyond the range the tables were built with "
        f"(x_range {list(tx)} y_range {list(ty)}, {manifest}): agents and lanes outside it have no rows and no "
        f"prompts; rebuild them with `cli.py build-prompts --dataroot DATAROOT --work WORK "
        f"--x-range={wx[0]:g},{wx[1]:g} --y-range={wy[0]:g},{wy[1]:g}` (then `embed`), or set model.x_range / "
        f"model.y_range inside the tables' range")


def parse_range(spec: str, option: str) -> tuple[float, float]:
    """'-40,40' -> (-40.0, 40.0); VLPError naming the option otherwise."""
    try:
        lo, hi = (float(v) for v in str(spec).split(","))
    except ValueError:
        lo = hi = None
    if lo is None or not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
        raise VLPError(f"{option} {spec!r}: expected two finite, increasing numbers in metres, e.g. {option}=-30,30")
    return lo, hi


# ------------------------------------------------------------------ the ego box
# Footprint in our ego frame (x forward, y left; origin at the ego pose, i.e. the rear axle):
# ST-P3 / VAD's 4.084 m x 1.85 m box is centred 0.5 m ahead of the lidar, and LIDAR_TOP sits
# about 0.94 m ahead of the ego pose in nuScenes, so the centre is 0.5 + 0.94 = 1.44 m ahead of
# our trajectory points (docs/metrics.md, "The ego footprint").
EGO_LENGTH_M = 4.084  # along x
EGO_WIDTH_M = 1.85  # along y
EGO_HEIGHT_M = 1.56  # the Zoe's height (prompts' ego box only)
EGO_CENTRE_X_M = 1.44  # footprint centre ahead of the ego pose
EGO_AHEAD_OF_LIDAR_M = 0.5  # ST-P3 / VAD: footprint centre ahead of the lidar (PlanningMetric)
LIDAR_X_M = 0.943713  # nuScenes' LIDAR_TOP ahead of the ego pose (calibrated_sensor); VAD's lidar positions
