"""docs/integration.md's python blocks run, top to bottom, against a small exported bank file,
and its shell lines name real commands: the doc cannot drift from the code."""
import math
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch

from test_bank import write_cache
from vlp.core.bank import TextBank
from vlp.core.bank_file import save_bank_file

DOC = Path(__file__).resolve().parents[1] / "docs" / "integration.md"
LM = "tiny-lm"


def blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.S | re.M)


# the prompts behind the doc's stand-in samples (s0: ego, a0, a1, a lane divider and a crossing; s1: ego, a4)
PROMPTS = {
    "alp/ego/full/s0": "the ego car of s0", "alp/ego/full/s1": "the ego car of s1",
    "alp/fg/full/a0": "a car", "alp/fg/full/a1": "a car",  # one text -> one bank row
    "alp/fg/full/a4": "a truck",
    "alp/lane/full/s0/e0": "a lane divider", "alp/lane/full/s0/e1": "a ped crossing",
    "slp/ego/full/s0": "plan of s0: go straight", "slp/ego/full/s1": "plan of s1: turn left",
}


@pytest.fixture
def bank_file(tmp_path, monkeypatch):
    work = write_cache(tmp_path / "work", PROMPTS, lm=LM, dim=16)
    path = tmp_path / "bank-train.safetensors"
    save_bank_file(TextBank.load(work, LM, progress=False), path, {"lm": LM, "variant": "full", "split": "train"})
    monkeypatch.setenv("VLP_BANK", str(path))
    return path


def test_the_doc_has_the_promised_sections_and_code():
    text = DOC.read_text()
    for needle in ("x right, y forward", "x forward, y left", "nothing changes", "_parse_losses", "bev_embed",
                   "UniAD", "get_reference_points", "-rots - np.pi / 2", "gather=True", "export-bank"):
        assert needle in text, needle
    assert len(blocks(text, "python")) >= 5
    assert "from vlp." not in text and "import pyarrow" not in text  # the public API only, the core only


def test_the_doc_commands_exist():
    import cli

    lines = [l for b in blocks(DOC.read_text(), "text") for l in b.splitlines() if l.startswith("python cli.py")]
    assert len(lines) >= 3
    for line in lines:
        cmd = shlex.split(line)[2]
        assert cmd in cli.COMMANDS, line


def test_the_doc_code_runs_against_an_exported_bank(bank_file, capsys):
    ns: dict = {"__name__": "integration_doc"}
    for block in blocks(DOC.read_text(), "python"):
        exec(compile(block, str(DOC), "exec"), ns)
    losses = ns["losses"]
    assert set(losses) >= {"loss_plan_reg", "loss_alp", "loss_slp", "alp_scale", "alp_acc", "alp_n", "slp_acc"}
    # s0: ego + a0, a1 + 2 lanes = 5 agents; s1: ego + a4 = 2 -> 7, none empty
    assert losses["alp_n"].item() == 7 and losses["alp_empty"].item() == 0
    assert math.isfinite(losses["loss_alp"].item()) and losses["loss_alp"].item() > 0
    assert losses["slp_n"].item() == 2 and losses["loss_slp"].item() > 0  # one process: gather is a no-op
    assert ns["outs"]["bev_embed"].grad.abs().sum() > 0 and ns["alp"].F_bev.net[0].weight.grad is not None
    assert "loss_alp" in capsys.readouterr().out
    assert ns["bank"].manifest["split"] == "train"


def test_the_doc_masks_sit_where_vad_expects_them(bank_file):
    ns: dict = {"__name__": "integration_doc"}
    for block in blocks(DOC.read_text(), "python")[:3]:
        exec(compile(block, str(DOC), "exec"), ns)
    sample = {"sample_token": "s0", "lidar2ego": ns["vlp"].lidar2ego_matrix([0.943713, 0.0, 1.84023], [0.7071068, 0.0, 0.0, -0.7071068]),
              "ann_tokens": ["a0"], "boxes": np.array([[10.0, 2.0, 4.5, 1.9, 0.1]]),
              "lane_elements": [], "lane_kinds": [], "lanes": []}
    masks, rows = ns["alp_targets"](sample)
    # agent a0 at ego (10, 2) is lidar (x=-2, y=9.06): find it in VAD's own query order
    host = ns["layout"].from_bchw(masks[None].float())[0]  # (H*W, N) in VAD's bev_embed order
    n = torch.nonzero(host[:, 1]).flatten().numpy()
    h, w = n // 200, n % 200  # BEVFormer: query = h * bev_w + w
    lidar_x = -15 + (w + 0.5) * 30 / 200
    lidar_y = -30 + (h + 0.5) * 60 / 200
    assert abs(lidar_y.mean() - (10 - 0.943713)) < 0.2 and abs(lidar_x.mean() - (-2.0)) < 0.2
    assert rows.tolist() == ns["bank"].rows(["alp/ego/full/s0", "alp/fg/full/a0"]).tolist()
