"""ALP / SLP prompts: templates, vectorised rendering, and the `prompts.parquet` build.

One row per prompt (docs/contracts.md): `key = <paradigm>/<kind>/<variant>/<token>`; columns
key, paradigm, kind, token, sample_token, city, split, variant, text, text_hash (sha256 hex of
the UTF-8 text), plus label (detection class / lane kind / 'ego'), template_version and
clip_tokens (CLIP BPE ids incl. start/end, exact).

- `alp/ego`  one per sample: the ego car, its box at the origin, its future trajectory.
- `alp/fg`   one per agents row with `in_range` and a detection `label`: label, position,
             l x w x h, heading, future trajectory (valid steps of the 6).
- `alp/lane` one per lanes row: its kind and where it runs (4 points of the polyline).
- `slp/ego`  one per sample: the high-level command, current speed, future trajectory.

Templates (TEMPLATE_VERSION 2; all geometry in the sample's ego frame, x forward, y left,
metres; numbers rounded half away from zero to 0.1 m and 1 degree)::

    a car at 12.3,-4.5 size 4.6x1.9x1.7 heading 12° moves 0.6,0.1 1.2,0.2 1.8,0.3 ...
    the ego car, 4.1x1.9x1.6 m at the origin, moves 2.1,0.0 4.3,0.1 ...
    a lane divider through 12.3,-4.5 5.0,-4.4 -2.0,-4.3 -10.0,-4.3
    the ego car will turn left, speed 5.2 m/s, moves 2.1,0.0 4.3,0.3 ...

Sizes are length x width x height in metres. A trajectory ("moves ...") lists the future positions at 0.5 s steps as offsets from the
agent's printed position (for the ego: from the origin): printed position + offset = the
rounded future position. Trailing invalid steps are left out, an invalid step before a valid
one is written `?`; no valid step gives "future unknown", all valid offsets 0.0,0.0 give
"static". A full-variant prompt must fit CLIP's context (TOKEN_BUDGET ids incl. start/end);
where the 6 steps do not fit, the trajectory is written at 1 s steps ("moves each 1 s ...",
steps 2, 4, 6) — rare, for fast agents far from the ego. The CLIP token count is computed
exactly by `estimate_clip_tokens` (checked against the real CLIP BPE in the tests).

Variants (the paper's prompt-field ablation) each drop one field group:

    group    alp/ego             alp/fg                          alp/lane      slp/ego
    label    "the ego car"       "a car"                         "a lane divider"  -
    bbox     size at the origin  position, l x w x h, heading    its points        -
    traj     future trajectory   future trajectory               -             speed + trajectory
    command  -                   -                               -             "will turn left"

A dropped label is replaced by a neutral subject ("an object", "a map element") so the text
stays a sentence. A kind without the dropped group is still emitted for that variant, with
text identical to `full` (so stage two can look up every variant for every kind).
Changing any template string must bump TEMPLATE_VERSION (the rebuild fingerprint).
"""
from __future__ import annotations

# The package's modules, one job each: templates (phrases, field groups, TEMPLATE_VERSION), config
# (PromptConfig), text (number formatting, Arrow string pieces), tokens (CLIP token count), kinds
# (the pieces of each prompt kind), render (prompt tables), build (prompts.parquet + manifest).
from vlp.core.contracts import VARIANTS  # noqa: F401  (the variants are a shared contract)
from pipeline.prompts.templates import (  # noqa: F401
    COMMAND_PHRASES,
    DROPS,
    EGO_LABEL,
    GROUPS,
    KINDS,
    LABEL_PHRASES,
    LANE_PHRASES,
    NO_LABEL_AGENT,
    NO_LABEL_LANE,
    SLP_SUBJECT,
    TEMPLATE_VERSION,
)
from pipeline.prompts.config import (  # noqa: F401
    PromptConfig,
    parse_variants,
)
from pipeline.prompts.text import (  # noqa: F401  (index_of ... to_tenths: pipeline/controls.py)
    fixed_array,
    index_of,
    keep_rows,
    str_column,
    to_tenths,
    fmt1,
    fmt_deg,
    fmt_tenths,
    traj_phrase,
)
from pipeline.prompts.tokens import (  # noqa: F401
    content_tokens,
    estimate_clip_tokens,
)
from pipeline.prompts.kinds import (  # noqa: F401
    Pieces,
    ego_pieces,
    fg_pieces,
    lane_pieces,
    lane_points,
)
from pipeline.prompts.render import (  # noqa: F401
    PROMPT_COLUMNS,
    pieces_tables,
    prompt_schema,
    render_prompts,
    select_rows,
    text_hashes,
)
from pipeline.prompts.build import (  # noqa: F401
    FORMAT_VERSION,
    build_prompts,
    format_stats,
    prompts_fingerprint,
    prompts_up_to_date,
    write_prompts,
)
