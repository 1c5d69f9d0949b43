"""The build's progress log: warnings (kept for the manifest and logged), per-stage wall and CPU times."""
from __future__ import annotations

import time

from vlp.core.log import get_logger, progress as progress_bar

logger = get_logger(__name__)


class BuildLog:
    """Collects warnings (logged as `warning: ...`) and per-stage wall times."""

    STAGES = 10  # read, fingerprint, samples, agents, cameras, lanes, 4 writes

    def __init__(self, progress: bool):
        self.progress = progress
        self.bar = progress_bar(total=self.STAGES, desc="build tables", unit="stage", disable=not progress, leave=False)
        self.warnings: list[str] = []
        self.timings: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._t = time.perf_counter()
        self._c = time.process_time()

    def warn(self, msg: str) -> None:
        self.warnings.append(msg)
        logger.warning("%s", msg)

    def info(self, msg: str) -> None:
        if self.progress:
            self.bar.close()
            logger.info(msg)

    def lap(self, stage: str) -> None:
        now, cpu = time.perf_counter(), time.process_time()
        self.timings[stage] = round(self.timings.get(stage, 0.0) + now - self._t, 4)
        self.cpu[stage] = round(self.cpu.get(stage, 0.0) + cpu - self._c, 4)
        self._t, self._c = now, cpu
        self.bar.set_postfix_str(f"{stage} done")
        self.bar.update(1)
