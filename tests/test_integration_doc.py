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
from vlp.core.targets import BankTargets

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


LIDAR2EGO = [[0.0, 1.0, 0.0, 0.943713], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.84023], [0.0, 0.0, 0.0, 1.0]]  # nuScenes'


@pytest.fixture
def bank_file(tmp_path, monkeypatch):
    """A bank exported with targets: s0 (a0, a1, a lane divider e0 and a crossing e1), s1 (a4), VAD's range."""
    work = write_cache(tmp_path / "work", PROMPTS, lm=LM, dim=16)
    path = tmp_path / "bank-train.safetensors"
    targets = BankTargets(
        ["s0", "s1"], [LIDAR2EGO, LIDAR2EGO], [0, 0, 1], ["alp/fg/full/a0", "alp/fg/full/a1", "alp/fg/full/a4"],
        ["car", "car", "truck"], [[10.0, 2.0, 0.5, 4.5, 1.9, 1.6, 0.1], [-8.0, -3.0, 0.5, 4.5, 1.9, 1.6, 3.0],
                                  [20.0, 0.0, 1.0, 8.0, 2.5, 3.0, 0.0]],
        [0, 0], ["alp/lane/full/s0/e0", "alp/lane/full/s0/e1"], ["lane_divider", "ped_crossing"],
        [np.array([[-20.0, 1.8], [25.0, 2.5]]), np.array([[12.0, -5.0], [15.0, -5.0], [15.0, 5.0], [12.0, 5.0]])],
        x_range=(-29.06, 30.94), y_range=(-15.0, 15.0))
    save_bank_file(TextBank.load(work, LM, progress=False), path, {"lm": LM, "variant": "full", "split": "train"}, targets=targets)
    monkeypatch.setenv("VLP_BANK", str(path))
    return path


def run_doc(upto=None) -> dict:
    ns: dict = {"__name__": "integration_doc"}
    for block in blocks(DOC.read_text(), "python")[:upto]:
        exec(compile(block, str(DOC), "exec"), ns)
    return ns


def code_lines(block: str) -> list[str]:
    return [l for l in block.splitlines() if l.strip() and not l.lstrip().startswith("#")]


def test_the_doc_has_the_promised_sections_and_code():
    text = DOC.read_text()
    for needle in ("x right, y forward", "x forward, y left", "nothing changes", "_parse_losses", "bev_embed",
                   "UniAD", "get_reference_points", "-rots - np.pi / 2", "gather=True", "export-bank", "--targets",
                   "--x-range=-29.06,30.94", "pip install path/to/vlp-toolkit/packaging/vlp-core"):
        assert needle in text, needle
    assert len(blocks(text, "python")) >= 4
    assert "from vlp." not in text and "import pyarrow" not in text  # the public API only, the core only


def test_the_glue_a_vad_user_writes_is_the_line_count_the_doc_states_and_under_20():
    text = DOC.read_text()
    stated = int(re.search(r"^## 2\. The glue \((\d+) lines\)$", text, flags=re.M).group(1))
    section = text.split("## 2. The glue", 1)[1].split("\n## ", 1)[0]
    glue = blocks(section, "python")[1]  # after the stand-ins
    config = blocks(section, "text")[0]  # the detector's new argument and the config's line
    assert len(code_lines(glue)) + len(code_lines(config)) == stated < 20


def test_the_doc_commands_exist():
    import cli

    lines = [l for b in blocks(DOC.read_text(), "text") for l in b.splitlines() if l.startswith("python cli.py")]
    assert len(lines) >= 3
    for line in lines:
        cmd = shlex.split(line)[2]
        assert cmd in cli.COMMANDS, line


def test_the_doc_code_runs_against_an_exported_bank(bank_file, capsys):
    ns = run_doc()
    losses = ns["losses"]
    assert set(losses) >= {"loss_plan_reg", "loss_alp", "loss_slp", "alp_scale", "alp_acc", "alp_n", "slp_acc", "vlp_missing"}
    # s0: ego + a0, a1 + 2 lanes = 5 agents; s1: ego + a4 = 2 -> 7, none empty, none missing
    assert losses["alp_n"].item() == 7 and losses["alp_empty"].item() == 0 and losses["vlp_missing"].item() == 0
    assert math.isfinite(losses["loss_alp"].item()) and losses["loss_alp"].item() > 0
    assert losses["slp_n"].item() == 2 and losses["loss_slp"].item() > 0  # one process: gather is a no-op
    assert ns["outs"]["bev_embed"].grad.abs().sum() > 0 and ns["self"].vlp_head.alp.F_bev.net[0].weight.grad is not None
    assert "loss_alp" in capsys.readouterr().out
    assert ns["self"].vlp_head.bank.manifest["split"] == "train"
    assert ns["t"].missing == 1 and len(ns["t"].rows) == 1 + 1 + 2  # the ego car, a0, the two lane elements


def test_the_doc_masks_sit_where_vad_expects_them(bank_file):
    ns = run_doc(upto=2)  # the stand-ins and the glue
    head = ns["self"].vlp_head
    t = head.targets("s0")
    assert t.rows.tolist() == head.bank.rows(["alp/ego/full/s0", "alp/fg/full/a0", "alp/fg/full/a1",
                                              "alp/lane/full/s0/e0", "alp/lane/full/s0/e1"]).tolist()
    # agent a0 at ego (10, 2) is lidar (x=-2, y=9.06): find it in VAD's own query order
    host = head.layout.from_bchw(t.masks[None].float())[0]  # (H*W, N) in VAD's bev_embed order
    n = torch.nonzero(host[:, 1]).flatten().numpy()
    h, w = n // 200, n % 200  # BEVFormer: query = h * bev_w + w
    lidar_x = -15 + (w + 0.5) * 30 / 200
    lidar_y = -30 + (h + 0.5) * 60 / 200
    assert abs(lidar_y.mean() - (10 - 0.943713)) < 0.2 and abs(lidar_x.mean() - (-2.0)) < 0.2
    # and the host's own lidar-frame box of a0 (section 3) gives the same cells
    own = head.targets("s0", boxes=[[-2.0, 10 - 0.943713, 4.5, 1.9, 0.1 + math.pi / 2]], keys=["a0"], frame="lidar",
                       lidar2ego=np.array(LIDAR2EGO))
    assert torch.equal(own.masks[1], t.masks[1])
