"""The core installs into another codebase: `import vlp` with only torch and numpy.

Each check runs in a fresh interpreter (`python -I`, a temp dir as cwd) that sees a *copy* of the
core (`vlp/__init__.py` and `vlp/core/`, not the model, training, evaluation or CLI above it) and
nothing else of this repository, with a `sys.meta_path` finder installed first
that refuses `data`, `pipeline`, `duckdb` and `transformers` (and, for the bank-file path, also
pyarrow, safetensors, tqdm and PIL): a host whose own `data/` package shadows ours still works.
"""
import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from test_bank import LM, PROMPTS, write_cache
from vlp.core.bank import TextBank
from vlp.core.bank_file import save_bank_file

REPO = Path(__file__).resolve().parents[1]

BLOCKER = """
import sys
BLOCKED = set({blocked!r})
class Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{{name}} is not importable in this test")
        return None
sys.meta_path.insert(0, Refuse())
"""


def run_isolated(tmp_path, body: str, blocked) -> dict:
    site = tmp_path / "site"
    (site / "vlp").mkdir(parents=True)  # the core alone: vlp/__init__.py and vlp/core/, nothing above it
    shutil.copy(REPO / "vlp" / "__init__.py", site / "vlp" / "__init__.py")
    shutil.copytree(REPO / "vlp" / "core", site / "vlp" / "core", ignore=shutil.ignore_patterns("__pycache__"))
    (site / "data").mkdir()  # a host's own `data` package next to ours: must never be imported
    (site / "data" / "__init__.py").write_text("raise RuntimeError('the host data package was imported')\n")
    script = BLOCKER.format(blocked=sorted(blocked)) + f"sys.path.insert(0, {str(site)!r})\n" + textwrap.dedent(body)
    r = subprocess.run([sys.executable, "-I", "-c", script], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


CORE_ONLY = {"data", "pipeline", "duckdb", "transformers", "pyarrow", "safetensors", "tqdm", "PIL"}


@pytest.fixture(scope="module")
def bank_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("files")
    work = write_cache(d / "work", PROMPTS)
    bank = TextBank.load(work, LM, dtype=torch.float16, progress=False)
    for suffix in (".safetensors", ".npz"):
        save_bank_file(bank, d / f"bank{suffix}", {"lm": LM, "variant": "full", "split": "all"})
    return d, work, bank


def test_the_core_runs_with_torch_and_numpy_alone(tmp_path, bank_files):
    d, _, bank = bank_files
    out = run_isolated(tmp_path, f"""
        import json, math
        import numpy as np, torch
        import vlp
        assert "torch" in sys.modules and not any(m in sys.modules for m in BLOCKED)
        torch.manual_seed(0)
        banks = [vlp.load_bank_file({str(d / "bank.safetensors")!r}), vlp.TextBank.from_file({str(d / "bank.npz")!r})]
        bank = banks[0]
        assert torch.equal(banks[0].emb, banks[1].emb) and banks[0].keys.tolist() == banks[1].keys.tolist()
        layout = vlp.BEVFormerLayout(pc_range=(-15.0, -30.0, -2.0, 15.0, 30.0, 2.0), bev_h=40, bev_w=20)
        embed = torch.randn(2, 40 * 20, 16, requires_grad=True)  # VAD's bev_embed (B, H*W, C)
        bev = layout.to_bchw(embed)  # (B, C, H, W)
        lidar2ego = vlp.lidar2ego_matrix([0.94, 0.0, 1.84], [0.7071068, 0.0, 0.0, -0.7071068])
        boxes = layout.boxes_from_ego(np.r_[vlp.ego_box(), [[10.0, 2.0, 4.5, 1.9, 0.1]]], lidar2ego)
        masks = torch.as_tensor(vlp.box_masks(boxes, layout.grid, frame="fl"))  # (2, H, W)
        rows = torch.as_tensor(bank.rows(["alp/ego/full/s1", "alp/fg/full/a1"]))
        alp = vlp.ALPLoss(text_dim=bank.dim, bev_dim=16, gather=True)
        slp = vlp.SLPLoss(text_dim=bank.dim, query_dim=16, gather=True)
        la = alp(bev, masks.repeat(2, 1, 1), torch.tensor([0, 0, 1, 1]), bank.emb[rows.repeat(2)], rows.repeat(2))
        srow = torch.as_tensor(bank.rows(["slp/ego/full/s1", "slp/ego/full/s1"]))
        ego = torch.randn(2, 1, 16, requires_grad=True)
        ls = slp(ego, bank.emb[srow], srow)
        (la["loss_alp"] + ls["loss_slp"]).backward()
        assert embed.grad.abs().sum() > 0 and alp.F_bev.net[0].weight.grad is not None
        grid = vlp.BEVGrid()
        lane = vlp.polyline_masks([np.array([[-20.0, 1.8], [25.0, 2.5]])], grid, 1.0)
        print(json.dumps({{"loss_alp": la["loss_alp"].item(), "alp_n": la["alp_n"].item(), "slp_n": ls["slp_n"].item(),
                          "cells": int(masks.sum()), "lane_cells": int(lane.sum()), "dim": bank.dim,
                          "rows": len(bank), "modules": sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED | {{"vlp"}})}}))
    """, CORE_ONLY)
    assert math_ok(out["loss_alp"]) and out["alp_n"] == 4 and out["slp_n"] == 2
    assert out["cells"] >= 4 and out["lane_cells"] > 40 and (out["dim"], out["rows"]) == (bank.dim, len(bank))
    assert all(m == "vlp" or m.startswith("vlp.") for m in out["modules"])


def math_ok(x) -> bool:
    return x == x and abs(x) != float("inf") and x > 0


def test_the_parquet_bank_falls_back_to_pyarrow_without_duckdb(tmp_path, bank_files):
    _, work, bank = bank_files
    out = run_isolated(tmp_path, f"""
        import json
        from vlp.core.bank import TextBank, default_reader
        b = TextBank.load({str(work)!r}, {LM!r}, progress=False)
        print(json.dumps({{"reader": default_reader(), "emb": b.emb.tolist(), "keys": b.keys.to_pylist(),
                          "duckdb": "duckdb" in sys.modules, "data": "data" in sys.modules}}))
    """, {"data", "pipeline", "duckdb", "transformers"})
    assert out["reader"] == "pyarrow" and not out["duckdb"] and not out["data"]
    assert out["keys"] == bank.keys.to_pylist()
    assert torch.equal(torch.tensor(out["emb"]), bank.emb.float())


def test_importing_vlp_or_its_error_type_costs_no_torch(tmp_path):
    out = run_isolated(tmp_path, """
        import json
        import vlp
        from vlp.core.errors import VLPError
        from vlp import VLPError as E2
        print(json.dumps({"torch": "torch" in sys.modules, "numpy": "numpy" in sys.modules, "same": VLPError is E2,
                          "all": sorted(vlp.__all__), "dir": all(n in dir(vlp) for n in vlp.__all__)}))
    """, CORE_ONLY)
    assert out == {"torch": False, "numpy": False, "same": True, "all": out["all"], "dir": True}
    assert {"ALPLoss", "SLPLoss", "TextBank", "load_bank_file", "BEVGrid", "box_masks", "BEVFormerLayout",
            "VLPError", "prompt_key", "gather_cat"} <= set(out["all"])
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        import vlp

        vlp.nope
