"""`PromptConfig` (what a build renders) and `parse_variants`."""
from __future__ import annotations

from dataclasses import dataclass

from vlp.core.contracts import EGO_HEIGHT_M, EGO_LENGTH_M, EGO_WIDTH_M, VARIANTS
from vlp.core.errors import VLPError
from pipeline.prompts.templates import DROPS


@dataclass
class PromptConfig:
    variants: tuple = VARIANTS          # which variants to render (each listed once)
    split: str = "all"                  # split spec (data/splits.py): train, val, city:boston, a&b, all
    token_budget: int = 76              # max CLIP ids (incl. start/end) of a full-variant prompt; < 77
    lane_points: int = 4                # points written per map element (by arc length)
    ego_size: tuple = (EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M)  # ego box l, w, h in m (vlp/core/contracts.py)


def parse_variants(spec: str | list | tuple | None) -> tuple:
    """'full,no-traj' -> ('full', 'no-traj'). Unknown names are a VLPError."""
    if spec is None:
        return VARIANTS
    names = [v.strip() for v in (spec.split(",") if isinstance(spec, str) else spec) if v.strip()]
    if not names:
        raise VLPError(f"--variants {spec!r} names no variant; choose from {', '.join(VARIANTS)}")
    bad = [v for v in names if v not in DROPS]
    if bad:
        raise VLPError(f"unknown prompt variant {bad[0]!r}; variants: {', '.join(VARIANTS)}")
    return tuple(dict.fromkeys(names))
