"""Seeding and the global RNG states (python, numpy, torch, CUDA): saved into checkpoints for an exact
`--resume` (vlp/train/train.py), and kept untouched around the validation pass (vlp/train/monitor.py)."""
from __future__ import annotations

import random
from contextlib import contextmanager

import numpy as np
import torch


def rng_state() -> dict:
    s = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        s["cuda"] = torch.cuda.get_rng_state_all()
    return s


def set_rng_state(s: dict) -> None:
    random.setstate(s["python"])
    np.random.set_state(s["numpy"])
    torch.set_rng_state(s["torch"])
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


@contextmanager
def rng_preserved(seed: int | None = None):
    """Run a block without touching the global RNGs: their states are saved and restored (the block
    starts from `seed` when given, so it draws the same numbers every time). Resume stays exact."""
    saved = rng_state()
    try:
        if seed is not None:
            seed_all(seed)
        yield
    finally:
        set_rng_state(saved)
