"""VLP's importable core: what a host planner (VAD, UniAD, your own) needs to add ALP / SLP.

    import vlp
    bank = vlp.load_bank_file("bank-train.safetensors")          # cli.py export-bank wrote it
    alp = vlp.ALPLoss(text_dim=bank.dim, bev_dim=256, gather=True)
    slp = vlp.SLPLoss(text_dim=bank.dim, query_dim=512, gather=True)

The core needs only torch and numpy (a Parquet cache additionally pyarrow, and duckdb when
installed); it never imports our `data/` or `pipeline/` packages or `transformers`. Names are
imported lazily on first use (PEP 562), so `from vlp.errors import VLPError` stays cheap.
Walk-through: docs/integration.md.
"""
from __future__ import annotations

import importlib

# public name -> the module that defines it
_EXPORTS = {
    # losses (vlp/losses.py)
    "ALPLoss": "vlp.losses", "SLPLoss": "vlp.losses", "Adapter": "vlp.losses",
    "contrastive_loss": "vlp.losses", "masked_mean_pool": "vlp.losses",
    # data parallel (vlp/dist.py)
    "gather_cat": "vlp.dist",
    # text bank (vlp/bank.py, vlp/bank_file.py)
    "TextBank": "vlp.bank", "sample_negatives": "vlp.bank",
    "load_bank_file": "vlp.bank_file", "save_bank_file": "vlp.bank_file",
    # BEV grid, GT rasterisation, host layouts
    "BEVGrid": "vlp.grid",
    "box_masks": "vlp.raster", "polyline_masks": "vlp.raster", "polygon_masks": "vlp.raster", "ego_box": "vlp.raster",
    "BEVFormerLayout": "vlp.bevformer", "lidar2ego_matrix": "vlp.bevformer",
    # contracts
    "VLPError": "vlp.errors",
    "prompt_key": "vlp.contracts", "parse_prompt_key": "vlp.contracts", "VARIANTS": "vlp.contracts",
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
