"""The agents table in a worker process (`jobs=2`): spawn, run, and collect its result."""
from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from vlp.core.errors import VLPError
from data.tables.agents import AGENT_TABLES, agents_table
from data.tables.config import TablesConfig
from data.tables.log import BuildLog
from data.tables.samples import SampleOrder
from data.tables.write import write_table
from data import nuscenes


PARALLEL_MIN_BYTES = 64 << 20  # auto jobs: the agents worker pays off from a sample_annotation.json this big


def auto_jobs(root: Path, version: str) -> int:
    p = root / version / "sample_annotation.json"
    big = p.is_file() and p.stat().st_size >= PARALLEL_MIN_BYTES
    return 2 if big and (os.cpu_count() or 1) >= 2 else 1


def start_agents_worker(root: Path, version: str, smp: "SampleOrder", cfg: TablesConfig, out: Path, fp: str,
                         files: dict[str, str]):
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # a fresh interpreter: forking a process with Arrow threads is unsafe
    recv, send = ctx.Pipe(duplex=False)
    payload = {"pos_of_row": smp.pos_of_row, "nextk": smp.nextk, "ego_R": smp.ego_R, "ego_t": smp.ego_t,
               "scene_of": smp.scene_of}
    want = {f"{version}/{t}.json": files.get(f"{version}/{t}.json") for t in AGENT_TABLES}
    p = ctx.Process(target=_agents_worker, args=(str(root), version, payload, asdict(cfg), str(out), fp, want, send),
                    name="vlp-agents", daemon=True)
    p.start()
    send.close()
    return p, recv


def finish_agents_worker(worker) -> dict:
    p, recv = worker
    try:
        res = recv.recv()
    except EOFError:
        p.join()
        raise VLPError(f"the agents worker process died (exit code {p.exitcode}; out of memory?); "
                       "rerun build-tables with --jobs 1") from None
    p.join()
    if "error" in res:
        raise VLPError(res["error"])
    if "crash" in res:
        raise RuntimeError(f"agents worker failed:\n{res['crash']}")
    return res


def _agents_worker(root: str, version: str, payload: dict, cfg: dict, out: str, fp: str,
                   want: dict[str, str], conn) -> None:
    """Worker process: read the annotation tables, build agents, write agents.parquet atomically."""
    import traceback

    try:
        log = BuildLog(progress=False)
        cfg_ = TablesConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
        db = nuscenes.load(root, version, progress=False, tables=AGENT_TABLES)
        for rel, h in db.hashes.items():
            if want.get(rel) != h:
                raise VLPError(f"{rel}: changed while the tables were being built; run the command again")
        log.lap("read")
        smp = SampleOrder(rows=np.zeros(0, np.int64), scene_of=payload["scene_of"], frame_idx=np.zeros(0, np.int64),
                       prev=np.zeros(0, np.int64), nextk=payload["nextk"], pos_of_row=payload["pos_of_row"],
                       ego_t=payload["ego_t"], ego_R=payload["ego_R"])
        agents = agents_table(db, smp, cfg_, log)
        del db
        log.lap("agents")
        entry = write_table(Path(out), "agents", agents, fp)
        log.lap("write agents")
        conn.send({"entry": entry, "warnings": log.warnings, "timings": log.timings, "cpu": log.cpu})
    except VLPError as e:
        conn.send({"error": str(e)})
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send({"crash": traceback.format_exc()})
    finally:
        conn.close()
