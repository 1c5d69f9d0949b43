"""`build_tables`: all four tables, then the manifest (written last); `ensure_tables`: build them when missing or stale."""
from __future__ import annotations

import os
import time
from dataclasses import asdict
from pathlib import Path

from vlp.core.errors import VLPError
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
    out = tables_dir(work)
    log = BuildLog(progress)
    t0 = time.perf_counter()
    # A rebuild first withdraws the old commit marker: a crash midway leaves no manifest
    # pointing at a mix of old and new tables.
    (out / "manifest.json").unlink(missing_ok=True)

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
    manifest = write_manifest(out / "manifest.json", manifest, "tables")
    log.info(f"tables written to {out}: " + ", ".join(f"{n} {manifest['tables'][n]['rows']} rows"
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
