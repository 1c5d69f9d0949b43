"""Bounds a command checks before it allocates or deletes anything: memory and devices.

- `available_memory()`: bytes the process may still take (MemAvailable, capped by a cgroup limit).
- `check_fits(nbytes, what, hint)`: VLPError when an allocation cannot fit, *before* it is made
  (`embed --lm random --dim 50000000` asks for terabytes; `train --history 10000` likewise).
- `check_device(device, option)`: `cpu`, `cuda` or `cuda:N` that this machine has; anything else
  (`tpu`, `cuda:7` on a one-GPU machine, `cuda` without CUDA) is one line naming the option.

Standard library at the top; torch only inside `check_device`.
"""
from __future__ import annotations

import os
import re

from vlp.core.errors import VLPError

# what the estimate may use of the memory available (the rest: the interpreter, libraries, page cache)
USABLE_FRACTION = 0.9


def _cgroup_limit() -> int | None:
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = open(path).read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 1 << 60:
            return int(text)
    return None


def available_memory() -> int:
    """Bytes of memory available to this process now: /proc/meminfo's MemAvailable (the whole
    physical memory where it cannot be read), no more than a cgroup's limit."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            avail = 1 << 62  # unknown: do not refuse
    limit = _cgroup_limit()
    return min(avail, limit) if limit else avail


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"


def check_fits(nbytes: float, what: str, hint: str = "", available: int | None = None) -> None:
    """Refuse (VLPError naming `what`, the estimate and what is available) an allocation of `nbytes`
    that does not fit in `USABLE_FRACTION` of the available memory; nothing has been allocated yet."""
    avail = available_memory() if available is None else int(available)
    if nbytes > USABLE_FRACTION * avail:
        raise VLPError(f"{what} needs about {human_bytes(nbytes)} of memory, more than this machine has available "
                       f"({human_bytes(avail)}); refused before allocating it{'; ' + hint if hint else ''}")


_DEVICE = re.compile(r"^(cpu|cuda)(?::(\d+))?$")


def check_device(device: str, option: str = "--device") -> str:
    """`device` if this machine has it: cpu, cuda, cuda:N (N < the number of GPUs). VLPError otherwise."""
    m = _DEVICE.match(str(device))
    if not m or (m.group(1) == "cpu" and m.group(2) is not None):
        raise VLPError(f"{option} {device!r}: expected cpu, cuda or cuda:N")
    if m.group(1) == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise VLPError(f"{option} {device}: no CUDA device is available (torch {torch.__version__}); use cpu")
        n = torch.cuda.device_count()
        if m.group(2) is not None and int(m.group(2)) >= n:
            raise VLPError(f"{option} {device}: this machine has {n} CUDA device(s) (cuda:0 to cuda:{n - 1})")
    return str(device)
