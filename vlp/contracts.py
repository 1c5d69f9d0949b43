"""The contracts that several parts of the toolkit share, each defined once here and imported.

Only the standard library: the prompt builder (`pipeline/`), the tables (`data/`), the dataset
(`vlp/data.py`), the metrics and the plots all import these names, and so can a host codebase
(VAD, UniAD) that uses the core alone. A second literal copy of any of them is a bug waiting for
the first edit; `tests/test_contracts.py` greps the tree for copies.

- **Prompt keys**: `<paradigm>/<kind>/<variant>/<token>` (docs/contracts.md), e.g.
  `alp/fg/full/<sample_annotation token>`, `slp/ego/no-traj/<sample token>`.
- **Variants**: which prompt fields a text holds (`full` or one field group dropped).
- **The ego box**: nuScenes' Renault Zoe footprint as ST-P3 / VAD use it, placed in our ego frame.
"""
from __future__ import annotations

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
        from vlp.errors import VLPError

        raise VLPError(f"not a prompt key: {key!r} (expected <paradigm>/<kind>/<variant>/<token> with "
                       f"paradigm/kind one of {['/'.join(k) for k in PROMPT_KINDS]} and variant one of {list(VARIANTS)})")
    return parts[0], parts[1], parts[2], parts[3]


# ------------------------------------------------------------------ the ego box
# Footprint in our ego frame (x forward, y left; origin at the ego pose, i.e. the rear axle):
# ST-P3 / VAD's 4.084 m x 1.85 m box is centred 0.5 m ahead of the lidar, and LIDAR_TOP sits
# about 0.94 m ahead of the ego pose in nuScenes, so the centre is 0.5 + 0.94 = 1.44 m ahead of
# our trajectory points (docs/metrics.md, "The ego footprint").
EGO_LENGTH_M = 4.084  # along x
EGO_WIDTH_M = 1.85  # along y
EGO_HEIGHT_M = 1.56  # the Zoe's height (prompts' ego box only)
EGO_CENTRE_X_M = 1.44  # footprint centre ahead of the ego pose
