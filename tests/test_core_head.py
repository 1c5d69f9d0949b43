"""The host's ground truth without our tables: `export-bank --targets` (bank file format 2) and the
core `VLPHead` (vlp/core/head.py, vlp/core/targets.py), on a synthetic world run through the real
pipeline (synth -> build-prompts in VAD's grid range -> embed --lm random -> export-bank --targets)."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

import vlp
from vlp.core import bank_file
from vlp.core.bank import load_bank_file
from vlp.core.bank_file import save_bank_file
from vlp.core.errors import VLPError
from vlp.core.raster import box_masks

REPO = Path(__file__).resolve().parents[1]
VAD = vlp.BEVFormerLayout(pc_range=(-15.0, -30.0, -2.0, 15.0, 30.0, 2.0), bev_h=100, bev_w=50)  # 0.6 m cells


def lidar_x_m(dataroot: Path) -> float:
    """How far ahead of the ego pose the world's LIDAR_TOP sits (nuScenes: 0.94 m; ours: its own rig)."""
    version = next(p for p in dataroot.iterdir() if (p / "sensor.json").is_file())
    (lidar,) = [s["token"] for s in json.loads((version / "sensor.json").read_text()) if s["channel"] == "LIDAR_TOP"]
    xs = {round(c["translation"][0], 2) for c in json.loads((version / "calibrated_sensor.json").read_text())
          if c["sensor_token"] == lidar}
    assert len(xs) == 1
    return xs.pop()


def cli(*args, cwd=REPO):
    r = subprocess.run([sys.executable, str(REPO / "cli.py"), "-q", *args], capture_output=True, text=True, cwd=cwd)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("head")
    cli("synth", "--out", str(d / "root"), "--scenes", "2", "--no-images", "--no-lidar")
    t = lidar_x_m(d / "root")  # VAD's grid (lidar y in [-30, 30]) covers ego x in [-30 + t, 30 + t]
    cli("build-prompts", "--dataroot", str(d / "root"), "--work", str(d / "work"), f"--x-range={-30 + t:.2f},{30 + t:.2f}",
        "--y-range=-15,15")
    cli("embed", "--work", str(d / "work"), "--lm", "random", "--dim", "8", "--no-progress")
    out = cli("export-bank", "--work", str(d / "work"), "--lm", "random", "--split", "train", "--targets",
              "--out", str(d / "bank.safetensors"))
    assert "targets of" in out.stdout
    cli("export-bank", "--work", str(d / "work"), "--lm", "random", "--split", "train", "--targets", "--out", str(d / "bank.npz"))
    return d


def test_the_bank_file_holds_each_samples_prompted_agents_lanes_and_calibration(world):
    bank = load_bank_file(world / "bank.safetensors")
    t = bank.targets
    assert bank.manifest["format"] == bank_file.BANK_FILE_FORMAT == 3 and bank.manifest["targets"]["frame"] == "ego"
    lx = lidar_x_m(world / "root")
    assert (t.x_range, t.y_range) == ((round(-30 + lx, 2), round(30 + lx, 2)), (-15.0, 15.0))
    keys = bank.keys.tolist()
    # exactly the agents and lane elements the bank has prompts for, and every sample's ego prompt
    assert sorted(t.agent_keys) == sorted(k for k in keys if k.startswith("alp/fg/full/"))
    assert sorted(t.lane_keys) == sorted(k for k in keys if k.startswith("alp/lane/full/"))
    assert sorted(t.samples) == sorted(k.split("/")[3] for k in keys if k.startswith("alp/ego/full/"))
    agents = {r["token"]: r for r in pq.read_table(world / "work" / "tables" / "agents.parquet").to_pylist()}
    lanes = pq.read_table(world / "work" / "tables" / "lanes.parquet").to_pylist()
    samples = {r["sample_token"]: r for r in pq.read_table(world / "work" / "tables" / "samples.parquet").to_pylist()}
    for tok in t.samples[:5]:
        gt = t.sample(tok)
        np.testing.assert_allclose(gt.lidar2ego, np.reshape(samples[tok]["lidar2ego"], (4, 4)), atol=1e-6)
        for key, label, box in zip(gt.agent_keys, gt.labels, gt.boxes):
            row = agents[key.split("/")[3]]
            assert row["sample_token"] == tok and row["label"] == label and row["in_range"]
            np.testing.assert_allclose(box, [row[f] for f in ("x", "y", "z", "l", "w", "h", "yaw")], atol=1e-4)
        mine = {r["token"]: r for r in lanes if r["sample_token"] == tok}
        assert sorted(k.split("/", 3)[3] for k in gt.lane_keys) == sorted(mine)
        for key, kind, pts in zip(gt.lane_keys, gt.lane_kinds, gt.lanes):
            lane = mine[key.split("/", 3)[3]]
            assert kind == lane["kind"]
            np.testing.assert_allclose(pts, np.asarray(lane["points"]), atol=1e-4)
    npz = load_bank_file(world / "bank.npz").targets
    assert npz.samples == t.samples and npz.agent_keys == t.agent_keys and np.array_equal(npz.boxes, t.boxes)
    with pytest.raises(VLPError, match=r"no sample 'nope'.*export-bank .*--targets"):
        t.sample("nope")


def test_format_1_files_still_load_and_unknown_formats_are_refused(world, tmp_path, monkeypatch):
    bank = load_bank_file(world / "bank.safetensors")
    monkeypatch.setattr(bank_file, "BANK_FILE_FORMAT", 1)
    save_bank_file(bank, tmp_path / "v1.safetensors", {"lm": "random", "variant": "full", "split": "train"})
    old = load_bank_file(tmp_path / "v1.safetensors")
    assert old.manifest["format"] == 1 and old.targets is None and torch.equal(old.emb, bank.emb)
    monkeypatch.setattr(bank_file, "BANK_FILE_FORMAT", 4)
    save_bank_file(bank, tmp_path / "v4.npz", {"lm": "random", "variant": "full", "split": "train"})
    with pytest.raises(VLPError, match=r"format 4, this version reads formats 1, 2, 3"):
        load_bank_file(tmp_path / "v4.npz")
    head = vlp.VLPHead(tmp_path / "v1.safetensors", VAD, bev_dim=8)  # no targets: no range to check
    with pytest.raises(VLPError, match=r"holds no targets; re-export it with: python cli.py export-bank .*--targets"):
        head.targets(bank.targets.samples[0])


def test_the_head_turns_a_sample_token_into_losses_that_train(world):
    head = vlp.VLPHead(world / "bank.safetensors", VAD, bev_dim=8)  # the bank's range is the grid's: no error
    tokens = head.bank.targets.samples[:3]
    targets = [head.targets(t) for t in tokens]
    for t, tok in zip(targets, tokens):
        gt = head.bank.targets.sample(tok)
        n = 1 + len(gt.agent_keys) + len(gt.lane_keys)  # the ego car first
        assert t.masks.shape == (n, 100, 50) and t.masks.dtype == torch.bool and t.missing == 0
        assert t.rows.tolist() == head.bank.rows([f"alp/ego/full/{tok}", *gt.agent_keys, *gt.lane_keys]).tolist()
        assert t.slp_row == head.bank.rows([f"slp/ego/full/{tok}"])[0]
    torch.manual_seed(0)
    bev = torch.randn(3, 100 * 50, 8, requires_grad=True)  # VAD's bev_embed (B, H*W, C)
    ego = torch.randn(3, 1, 16, requires_grad=True)  # VAD's ego_feats (B, 1, 2C)
    out = head(bev, ego, targets)
    assert out["alp_n"].item() == sum(len(t.rows) for t in targets) and out["alp_empty"].item() == 0
    assert out["slp_n"].item() == 3 and out["vlp_missing"].item() == 0
    assert all(not v.requires_grad for k, v in out.items() if not k.startswith("loss"))
    (out["loss_alp"] + out["loss_slp"]).backward()
    assert bev.grad.abs().sum() > 0 and ego.grad.abs().sum() > 0 and head.alp.F_bev.net[0].weight.grad is not None
    w2 = vlp.VLPHead(world / "bank.safetensors", VAD, bev_dim=8, w_alp=2.0, w_slp=0.5)
    w2.load_state_dict(head.state_dict())
    out2 = w2(bev, ego, targets)
    assert math.isclose(out2["loss_alp"].item(), 2 * out["loss_alp"].item(), rel_tol=1e-5)
    assert math.isclose(out2["loss_slp"].item(), 0.5 * out["loss_slp"].item(), rel_tol=1e-5)


def test_the_bank_is_fp16_outside_the_state_dict_and_moves_with_the_module(world):
    head = vlp.VLPHead(world / "bank.safetensors", VAD, bev_dim=8)
    assert head.emb.dtype == torch.float16 and head.emb.shape == (len(head.bank), head.bank.dim)
    assert all(k.startswith(("alp.", "slp.")) for k in head.state_dict())  # adapters and logit scales only
    assert list(head.buffers()) == [] and not any(p.data_ptr() == head.emb.data_ptr() for p in head.parameters())
    head.double()
    assert head.alp.F_bev.net[0].weight.dtype == torch.float64 and head.emb.dtype == torch.float16  # dtype kept
    head.to("meta")  # a device move (as .cuda() is) takes the bank along
    assert head.emb.device.type == "meta" and head.emb.dtype == torch.float16 and head.bank.emb is head.emb


def test_the_frame_of_a_box_is_explicit(world):
    head = vlp.VLPHead(world / "bank.safetensors", VAD, bev_dim=8)
    T = vlp.lidar2ego_matrix([0.943713, 0.0, 1.84023], [0.7071068, 0.0, 0.0, -0.7071068])
    car = np.array([[10.0, 2.0, 4.5, 1.9, 0.1]])  # ego frame
    # the old trap: an ego-frame box straight into the BEVFormer grid is refused, not 0.94 m off
    with pytest.raises(ValueError, match=r"'ego' frame given for a grid in the 'fl' frame"):
        box_masks(vlp.ego_box(), VAD.grid)
    with pytest.raises(ValueError, match="frame must be one of"):
        head.masks(car, "lidar2")
    with pytest.raises(ValueError, match="need the sample's lidar2ego"):
        head.masks(car, "ego")
    ego_mask = head.masks(car, "ego", T)[0]
    np.testing.assert_array_equal(ego_mask, box_masks(VAD.boxes_from_ego(car, T), VAD.grid, frame="fl")[0])
    # its cells sit where the lidar sees it: 0.94 m behind in FL (forward = lidar y = ego x - 0.94)
    rows, cols = np.nonzero(ego_mask)
    xs, ys = VAD.grid.cell_centres()
    assert abs(xs[rows].mean() - (10.0 - 0.943713)) < 0.3 and abs(ys[cols].mean() - 2.0) < 0.3
    # the same box given in the lidar frame (x right, y forward; yaw from lidar x) gives the same mask
    lidar = np.array([[-2.0, 10.0 - 0.943713, 4.5, 1.9, 0.1 + math.pi / 2]])
    np.testing.assert_array_equal(head.masks(lidar, "lidar", T)[0], ego_mask)
    # and an ego-grid head puts a lidar-frame box back at its ego position
    grid = vlp.BEVGrid(x_range=(-30.0, 30.0), y_range=(-15.0, 15.0), bev_h=100, bev_w=50)
    ego_head = vlp.VLPHead(world / "bank.safetensors", grid, bev_dim=8, check_range=False)
    np.testing.assert_array_equal(ego_head.masks(lidar, "lidar", T)[0], box_masks(car, grid)[0])
    with pytest.raises(ValueError, match="need the sample's lidar2ego"):
        ego_head.masks(lidar, "lidar")


def test_keys_the_bank_lacks_are_dropped_and_counted_or_refused(world):
    path = world / "bank.safetensors"
    drop = vlp.VLPHead(path, VAD, bev_dim=8, missing="drop")
    tok = drop.bank.targets.samples[0]
    gt = drop.bank.targets.sample(tok)
    ann = [k.split("/")[3] for k in gt.agent_keys[:2]]
    boxes = gt.boxes[:2][:, [0, 1, 3, 4, 6]]
    t = drop.targets(tok, boxes=np.r_[boxes, [[5.0, 0.0, 4.0, 2.0, 0.0]]], keys=ann + ["an-unprompted-box"], frame="ego")
    assert t.missing == 1 and len(t.rows) == 1 + 2 + len(gt.lane_keys)  # the one unknown box left out
    out = drop(torch.randn(1, 100 * 50, 8), torch.randn(1, 16), [t])
    assert out["vlp_missing"].item() == 1 and out["alp_n"].item() == len(t.rows)
    gone = drop.targets("a-sample-of-another-split")  # nothing known of it: dropped whole, counted once
    assert gone.missing == 1 and len(gone.rows) == 0 and gone.slp_row == -1
    both = drop(torch.randn(2, 100 * 50, 8), torch.randn(2, 16), [t, gone])
    assert both["slp_n"].item() == 1 and both["vlp_missing"].item() == 2
    strict = vlp.VLPHead(path, VAD, bev_dim=8, missing="raise")
    with pytest.raises(VLPError, match=r"1 of \d+ prompt keys of sample .* not in the bank file .*an-unprompted-box.*missing='drop'"):
        strict.targets(tok, boxes=np.r_[boxes, [[5.0, 0.0, 4.0, 2.0, 0.0]]], keys=ann + ["an-unprompted-box"], frame="ego")
    with pytest.raises(VLPError, match="no sample 'a-sample-of-another-split'"):
        strict.targets("a-sample-of-another-split")
    with pytest.raises(ValueError, match="need their keys"):
        drop.targets(tok, boxes=boxes)


def test_a_bank_prompted_in_another_range_than_the_grid_is_refused_with_the_fix(world, tmp_path):
    bank = load_bank_file(world / "bank.safetensors")
    t = bank.targets
    t.x_range = (-30.0, 30.0)  # the tables' default range, which VAD's grid does not cover
    save_bank_file(bank, tmp_path / "default-range.safetensors", {"lm": "random", "variant": "full", "split": "train"}, targets=t)
    lo, hi = f"{-30 + lidar_x_m(world / 'root'):.2f}", f"{30 + lidar_x_m(world / 'root'):.2f}"
    with pytest.raises(VLPError, match=rf"ego x \[-30.0, 30.0\].*grid covers ego x \[{lo}, {hi}\].*--x-range={lo},{hi}"):
        vlp.VLPHead(tmp_path / "default-range.safetensors", VAD, bev_dim=8)
    vlp.VLPHead(tmp_path / "default-range.safetensors", VAD, bev_dim=8, check_range=False)  # accepted on request
    ours = vlp.BEVGrid(x_range=(-30.0, 30.0), y_range=(-15.0, 15.0), bev_h=100, bev_w=50)
    vlp.VLPHead(tmp_path / "default-range.safetensors", ours, bev_dim=8)  # our own ego grid: the same range
