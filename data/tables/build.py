"""`build_tables`: all four tables, then the manifest (written last); `ensure_tables`: build them when missing or stale.

A rebuild never touches the tables it replaces until the new ones are all written: they are built
in `WORK/tables/.build-<pid>/` (beside the old ones, same file system), and only then is the old
manifest withdrawn, each table moved into place (`os.replace`) and the new manifest written. A build
that fails (a corrupt input, a full disk, Ctrl-C) leaves the old tables committed and loadable, and
its staging folder is removed (or, after a kill -9, by the next build). The build holds the WORK's
writer lock (`vlp.core.fileio.writer_lock`): a second build of the same WORK is refused.
"""
from __future__ import annotations

import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path

from vlp.core.errors import VLPError
from vlp.core.fileio import writer_lock
from vlp.core.log import get_logger
from data.tables.agents import AGENT_TABLES, agents_table
from data.tables.cameras import cameras_table
from data.tables.config import FORMAT_VERSION, TABLE_NAMES, TablesConfig, tables_dir
from data.tables.lanes import lanes_table
from data.tables.log import BuildLog
from data.tables.manifest import input_fingerprint, tables_status
from data.tables.samples import keyframe_sample_data, order_samples, samples_table, scene_info
from data.tables.workers import auto_jobs, finish_agents_worker, start_agents_worker
from data.tables.write import write_table
from data import nuscenes
from vlp.core.manifest import write_manifest

logger = get_logger(__name__)


def build_tables(dataroot: str | os.PathLike, version: str | None, work: str | os.PathLike,
                 progress: bool = True, cfg: TablesConfig | None = None, jobs: int | None = None) -> dict:
    """Build all four tables and the manifest (written last). Returns the manifest.

    `jobs` = 2 builds the agents table (the JSON of ~1.2M annotations and their futures) in a
    worker process while this one builds samples, cameras and lanes; 1 does all here. Default:
    2 when sample_annotation.json is large (>= 64 MiB) and there are two cores. The tables are
    identical either way.
    """
    cfg = cfg or TablesConfig()
    root = Path(dataroot)
    version = nuscenes.resolve_version(root, version)
    nuscenes.require_tables(root, version)
    jobs = auto_jobs(root, version) if jobs is None else max(1, int(jobs))
    final = tables_dir(work)
    with writer_lock(work, "WORK", "or use another --work"):
        _remove_stale_staging(final)
        out = final / f"{STAGING_PREFIX}{os.getpid()}"
        out.mkdir(parents=True)
        try:
            return _build_into(root, version, cfg, jobs, progress, out, final)
        finally:
            shutil.rmtree(out, ignore_errors=True)


STAGING_PREFIX = ".build-"


def _remove_stale_staging(tables: Path) -> None:
    """Staging folders of builds that died (kill -9): their pid no longer runs (the WORK lock is ours)."""
    if not tables.is_dir():
        return
    for d in tables.glob(f"{STAGING_PREFIX}*"):
        shutil.rmtree(d, ignore_errors=True)


def _swap_in(out: Path, final: Path, names) -> None:
    """Move the staged tables over the old ones: the old manifest is withdrawn first (so no manifest ever
    points at a mix of old and new tables), the new one written last by the caller."""
    (final / "manifest.json").unlink(missing_ok=True)
    for name in names:
        os.replace(out / f"{name}.parquet", final / f"{name}.parquet")


def _build_into(root: Path, version: str, cfg: TablesConfig, jobs: int, progress: bool, out: Path,
                final: Path) -> dict:
    log = BuildLog(progress)
    t0 = time.perf_counter()

    here = [t for t in nuscenes.TABLES if jobs == 1 or t not in AGENT_TABLES or t == "sample"]
    db = nuscenes.load(root, version, progress=progress, keyframes_only=True, tables=here)  # hashes what it parses
    log.lap("read")
    fp, files = input_fingerprint(root, version, cfg, known=db.hashes)
    log.lap("fingerprint")

    scenes = scene_info(db, log)
    smp = order_samples(db, scenes, cfg, log)
    sd = keyframe_sample_data(db, smp, log)
    samples = samples_table(db, scenes, smp, sd, cfg, log)
    log.lap("samples")
    entries: dict[str, dict] = {}
    worker = None
    try:
        if jobs == 1:
            entries["agents"] = write_table(out, "agents", agents_table(db, smp, cfg, log), fp)
            log.lap("agents")
        else:
            worker = start_agents_worker(root, version, smp, cfg, out, fp, files)
        cameras = cameras_table(db, smp, sd, log)
        log.lap("cameras")
        lanes, map_hashes = lanes_table(root, samples, cfg, log)
        log.lap("lanes")
        for rel, h in map_hashes.items():
            if files.get(rel) != h:
                raise VLPError(f"{rel}: changed while the tables were being built; run the command again")
        del db
        for name, t in (("samples", samples), ("lanes", lanes), ("cameras", cameras)):
            entries[name] = write_table(out, name, t, fp)
            log.lap(f"write {name}")
        if worker is not None:
            res = finish_agents_worker(worker)
            worker = None
            log.warnings += res["warnings"]
            for k, v in res["timings"].items():
                log.timings[f"worker: {k}"] = v
            for k, v in res["cpu"].items():
                log.cpu[f"worker: {k}"] = v
            entries["agents"] = res["entry"]
            log.lap("wait for agents")
    finally:
        if worker is not None:  # an error here: stop the worker, it must not outlive the build
            worker[0].terminate()
            worker[0].join()
    nan_v = entries["agents"].pop("nan_velocity")
    for e in entries.values():
        e.pop("nan_velocity", None)
    manifest = {
        "format": FORMAT_VERSION,
        "fingerprint": fp,
        "dataroot": str(root.resolve()),
        "version": version,
        "config": asdict(cfg),
        "inputs": files,
        "tables": {n: entries[n] for n in TABLE_NAMES},
        "stats": {"scenes": len(set(samples.column("scene_token").to_pylist())),
                  "agents_nan_velocity": nan_v},
        "warnings": log.warnings,
        "jobs": jobs,
        "timings_s": log.timings,
        "cpu_s": log.cpu,  # CPU time per stage (its process, all threads): the load-independent figure
        "total_s": round(time.perf_counter() - t0, 3),
    }
    _swap_in(out, final, TABLE_NAMES)
    manifest = write_manifest(final / "manifest.json", manifest, "tables")
    log.info(f"tables written to {final}: " + ", ".join(f"{n} {manifest['tables'][n]['rows']} rows"
                                                      for n in TABLE_NAMES) + f" in {manifest['total_s']:.1f} s")
    return manifest


def ensure_tables(dataroot: str | os.PathLike, version: str | None, work: str | os.PathLike,
                  progress: bool = True, force: bool = False, cfg: TablesConfig | None = None,
                  jobs: int | None = None) -> Path:
    """Build WORK/tables when missing or stale (or `force`); otherwise a no-op that says so."""
    ok, reason, version, fp = tables_status(dataroot, version, work, cfg)
    out = tables_dir(work)
    if ok and not force:
        if progress:
            logger.info(f"tables in {out} are up to date (fingerprint {fp[:12]}); nothing to do")
        return out
    if progress:
        logger.info(f"building tables in {out} ({'forced' if ok else reason})")
    build_tables(dataroot, version, work, progress=progress, cfg=cfg, jobs=jobs)
    return out
