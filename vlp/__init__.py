"""VLP's importable core: what a host planner (VAD, UniAD, your own) needs to add ALP / SLP.

    import vlp
    head = vlp.VLPHead("bank-train.safetensors", vlp.BEVFormerLayout(PC_RANGE, 200, 200), bev_dim=256)
    losses = head(outs["bev_embed"], outs["ego_feats"], [head.targets(token) for token in tokens])

(`cli.py export-bank --targets` wrote the bank; the losses alone: `vlp.ALPLoss`, `vlp.SLPLoss`.)
Installed alone into a host's environment (Python >= 3.8, torch >= 1.9, numpy) as the distribution
`vlp-core`: `pip install path/to/vlp-toolkit/packaging/vlp-core` (this file and `vlp/core/` only).

The core needs only torch and numpy (a Parquet cache additionally pyarrow, and duckdb when
installed); it never imports our `data/` or `pipeline/` packages or `transformers`. Names are
imported lazily on first use (PEP 562), so `from vlp.core.errors import VLPError` stays cheap.
Walk-through: docs/integration.md.
"""
from __future__ import annotations

import importlib

# public name -> the module that defines it
_EXPORTS = {
    # losses (vlp/core/losses.py)
    "ALPLoss": "vlp.core.losses", "SLPLoss": "vlp.core.losses", "Adapter": "vlp.core.losses",
    "contrastive_loss": "vlp.core.losses", "masked_mean_pool": "vlp.core.losses",
    # data parallel (vlp/core/dist.py)
    "gather_cat": "vlp.core.dist",
    # text bank (vlp/core/bank.py, vlp/core/bank_file.py)
    "TextBank": "vlp.core.bank", "sample_negatives": "vlp.core.bank", "NegativePool": "vlp.core.bank",
    "load_bank_file": "vlp.core.bank", "save_bank_file": "vlp.core.bank_file",
    # the host's ground truth in the bank file, and the head that turns it into the losses
    "BankTargets": "vlp.core.targets", "VLPHead": "vlp.core.head", "VLPTargets": "vlp.core.head",
    # BEV grid, GT rasterisation, host layouts
    "BEVGrid": "vlp.core.grid",
    "box_masks": "vlp.core.raster", "polyline_masks": "vlp.core.raster", "polygon_masks": "vlp.core.raster", "ego_box": "vlp.core.raster",
    "BEVFormerLayout": "vlp.core.bevformer", "lidar2ego_matrix": "vlp.core.bevformer",
    # contracts
    "VLPError": "vlp.core.errors",
    "prompt_key": "vlp.core.contracts", "parse_prompt_key": "vlp.core.contracts", "VARIANTS": "vlp.core.contracts",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'vlp' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # next access skips __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
