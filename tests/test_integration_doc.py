"""docs/integration.md's python blocks run, top to bottom, on fake tensors and a tiny fake WORK."""
import math
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from data.io import write_parquet_atomic
from test_bank import write_cache

DOC = Path(__file__).resolve().parents[1] / "docs" / "integration.md"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def write_tables(work: Path) -> dict:
    """samples / agents / lanes tables for 3 samples, and the prompts the doc's code must find."""
    samples = ["s0", "s1", "s2"]
    agents = [  # sample, token, label, in_range, x, y, l, w, yaw
        ("s0", "a0", "car", True, 10.0, 2.0, 4.5, 1.9, 0.1),
        ("s0", "a1", "car", True, -8.0, -3.0, 4.5, 1.9, 3.0),
        ("s0", "a2", "pedestrian", True, 5.0, -6.0, 0.6, 0.6, 0.0),
        ("s0", "a3", "", True, 3.0, 3.0, 1.0, 1.0, 0.0),  # no detection class: no prompt, must be skipped
        ("s1", "a4", "truck", True, 20.0, 0.0, 8.0, 2.5, 0.0),
        ("s1", "a5", "car", False, 40.0, 0.0, 4.5, 1.9, 0.0),  # out of range: no prompt, must be skipped
    ]
    cols = list(zip(*agents))
    write_parquet_atomic(work / "tables" / "samples.parquet", pa.table({"sample_token": samples}))
    write_parquet_atomic(work / "tables" / "agents.parquet", pa.table({
        "token": list(cols[1]), "sample_token": list(cols[0]), "label": list(cols[2]), "in_range": list(cols[3]),
        **{name: pa.array(cols[4 + k], pa.float32()) for k, name in enumerate(["x", "y", "l", "w", "yaw"])},
    }))
    lanes = [  # sample, element, kind, points
        ("s0", "e0", "lane_divider", [[-20.0, 1.8], [0.0, 1.7], [25.0, 2.5]]),
        ("s0", "e1", "ped_crossing", [[12.0, -5.0], [15.0, -5.0], [15.0, 5.0], [12.0, 5.0], [12.0, -5.0]]),
        ("s1", "e0", "boundary", [[-30.0, -7.0], [30.0, -7.5]]),
    ]
    pt = pa.list_(pa.list_(pa.float32(), 2))
    write_parquet_atomic(work / "tables" / "lanes.parquet", pa.table({
        "token": [f"{s}/{e}" for s, e, _, _ in lanes], "sample_token": [s for s, *_ in lanes],
        "element_token": [e for _, e, _, _ in lanes], "kind": [k for _, _, k, _ in lanes],
        "points": pa.array([p for *_, p in lanes], pt),
    }))
    prompts = {}
    for s in samples:
        prompts[f"alp/ego/full/{s}"] = f"the ego car of {s}"
        prompts[f"slp/ego/full/{s}"] = f"plan of {s}: go straight"
    for s, t, label, in_range, *_ in agents:
        if label and in_range:
            prompts[f"alp/fg/full/{t}"] = f"a {label}"  # a0 and a1 share a text
    for s, e, kind, _ in lanes:
        prompts[f"alp/lane/full/{s}/{e}"] = f"a {kind.replace('_', ' ')}"
    return prompts


@pytest.fixture
def fake_work(tmp_path, monkeypatch):
    work = tmp_path / "work"
    write_cache(work, write_tables(work), lm="tiny-lm", dim=16)
    monkeypatch.setenv("VLP_WORK", str(work))
    monkeypatch.setenv("VLP_LM", "tiny-lm")
    return work


def test_the_doc_has_the_promised_sections_and_code():
    text = DOC.read_text()
    for needle in ("x right, y forward", "x forward, y left", "nothing changes", "_parse_losses", "bev_embed", "UniAD"):
        assert needle in text
    assert len(python_blocks(text)) >= 4


def test_the_doc_code_runs_on_fake_tensors(fake_work, capsys):
    ns: dict = {"__name__": "integration_doc"}
    for block in python_blocks(DOC.read_text()):
        exec(compile(block, str(DOC), "exec"), ns)
    losses = ns["losses"]
    assert set(losses) >= {"loss_plan_reg", "loss_alp", "loss_slp", "alp_scale", "alp_acc", "alp_n", "slp_acc"}
    # s0: ego + a0, a1, a2 + 2 lanes = 6 agents; s1: ego + a4 + 1 lane = 3 -> 9, none empty
    assert losses["alp_n"].item() == 9 and losses["alp_empty"].item() == 0
    assert math.isfinite(losses["loss_alp"].item()) and losses["loss_alp"].item() > 0
    assert losses["slp_n"].item() == 2 and losses["loss_slp"].item() > 0  # single process: the batch's 2 samples
    assert losses["alp_scale"].item() == pytest.approx(1 / 0.07)
    assert "loss_alp" in capsys.readouterr().out
    # the masks the doc builds sit where VAD expects them: agent a0 (ego x=10, y=2) -> lidar (x=-2, y=9.06)
    masks, bidx, rows = ns["alp_inputs"](["s0"], [ns["NOMINAL_LIDAR"]])
    m = masks[1].cpu().numpy()  # [ego, a0, ...]
    r, c = np.nonzero(m)
    lidar_y = -30 + (r + 0.5) * 0.3
    lidar_x = -15 + (c + 0.5) * 0.15
    assert abs(lidar_y.mean() - (10 - 0.943713)) < 0.2 and abs(lidar_x.mean() - (-2.0)) < 0.2
    assert rows[1].item() == rows[2].item()  # a0 and a1 share a text -> one bank row
