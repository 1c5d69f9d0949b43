"""Researcher habits around training: a validation pass (val rows in metrics.jsonl, checkpoints/best.pt)
that leaves the training numbers and --resume exact, TensorBoard events equal to metrics.jsonl, the
--config file recorded in the run, `evaluate --checkpoint` on a real sealed checkpoint, and a log that
stays readable when stderr is a file."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import cli
from test_train import cfg_for, world  # noqa: F401 (world: the module's tiny dataset fixture)

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_thread")
TIMING = ("samples_per_s", "val_s")  # wall-clock fields: the only ones that may differ between equal runs


def rows(run, split=None) -> list[dict]:
    out = [json.loads(x) for x in (Path(run) / "metrics.jsonl").read_text().splitlines()]
    return [r for r in out if split is None or r.get("split", "train") == split]


def untimed(r: dict) -> dict:
    return {k: v for k, v in r.items() if k not in TIMING}


@pytest.fixture
def log_records():
    """The records the toolkit logs (its root logger may not propagate once cli.main has run)."""
    got: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record):
            got.append(record)

    h, root = Keep(level=logging.DEBUG), logging.getLogger("vlp")
    old = root.level
    root.addHandler(h)
    root.setLevel(logging.INFO)
    yield got
    root.removeHandler(h)
    root.setLevel(old)


def test_the_val_pass_writes_val_rows_keeps_the_best_and_leaves_training_untouched(world, tmp_path):
    """Dropout and bank negatives draw from the RNG: a val pass that consumed it would change the training."""
    from vlp.model.data import DrivingDataset
    from vlp.train.infer import predict
    from vlp.train.train import load_checkpoint, train

    common = dict(model={"dropout": 0.1}, vlp={"negatives": 2})
    off = cfg_for(world, train={"max_steps": 6, "tensorboard": False}, **common)
    on = cfg_for(world, train={"max_steps": 6, "val_every": 2, "val_samples": 3, "tensorboard": False}, **common)
    summary = train(on, tmp_path / "on", progress=False)
    train(off, tmp_path / "off", progress=False)
    assert [untimed(r) for r in rows(tmp_path / "on", "train")] == [untimed(r) for r in rows(tmp_path / "off")]
    val = rows(tmp_path / "on", "val")
    assert [(r["step"], r["epoch"], r["samples"]) for r in val] == [(2, 1, 3), (4, 1, 3), (6, 2, 3)]
    assert all(r["l2"] > 0 and {"loss", "loss_plan", "loss_occ", "loss_alp", "loss_slp"} <= set(r) for r in val)
    assert [r["step"] for r in rows(tmp_path / "on")] == [1, 2, 2, 3, 4, 4, 5, 6, 6]  # val row after its step's train row
    # best.pt: sealed, of the step with the lowest val L2 so far
    best = min(val, key=lambda r: r["l2"])
    assert [r["best"] for r in val] == [r["l2"] == min(v["l2"] for v in val[: i + 1]) for i, r in enumerate(val)]
    state = load_checkpoint(tmp_path / "on" / "checkpoints" / "best.pt")
    assert state["step"] == best["step"] and state["best_val"] == {"step": best["step"], "l2": best["l2"]}
    assert summary["best_val"]["step"] == best["step"]
    assert not (tmp_path / "off" / "checkpoints" / "best.pt").exists()
    assert json.loads((tmp_path / "on" / "config.json").read_text())["_run"]["val_samples"] == 3
    # the val L2 is the mean L2 (m) of the GT command's waypoints over valid steps, on the evenly spaced subset
    ds = DrivingDataset(on, "val", bank=None, use_alp=False, use_slp=False)
    pick = [0, 2, 3]  # 3 of the 4 val samples, evenly spaced
    p = predict(tmp_path / "on", "val", progress=False, precision="fp32")
    gt = np.stack([np.asarray(ds[i]["traj"]) for i in pick])  # (3, 6, 2)
    mask = np.stack([np.asarray(ds[i]["traj_mask"]) for i in pick]).astype(bool)  # (3, 6)
    d = np.linalg.norm(p["traj"][pick] - gt, axis=-1)  # (3, 6)
    assert val[-1]["l2"] == pytest.approx(d[mask].mean(), rel=1e-4)


def test_val_pass_restores_train_mode_and_the_rng(world):
    from vlp.core.bank import TextBank
    from vlp.train.monitor import val_pass, val_subset
    from vlp.train.train import TrainModule

    cfg = cfg_for(world, train={"val_every": 1, "val_samples": 2})
    bank = TextBank.load(cfg.data.work, "fake")
    ds, idx = val_subset(cfg, bank)
    module = TrainModule(cfg, bank.dim).train()
    before = torch.get_rng_state()
    a = val_pass(module, ds, idx, 2, bank.emb, "fp32", torch.device("cpu"), seed=1)
    assert module.training and all(m.training for m in module.modules())
    assert torch.equal(torch.get_rng_state(), before)
    torch.rand(5)  # the global RNG moves on; the pass draws from its own seed
    assert val_pass(module, ds, idx, 2, bank.emb, "fp32", torch.device("cpu"), seed=1) == a
    assert idx == [0, 3] and np.isfinite(a["l2"])


def test_resume_is_exact_with_the_val_pass_on(world, tmp_path):
    from vlp.train.train import load_checkpoint, train

    cfg = cfg_for(world, train={"epochs": 3, "max_steps": 6, "val_every": 2, "val_samples": 2}, model={"dropout": 0.1})
    train(cfg, tmp_path / "a", progress=False)
    cfg.train.max_steps = 3
    train(cfg, tmp_path / "b", progress=False)
    cfg.train.max_steps = 6
    train(cfg, tmp_path / "b", resume=True, progress=False)
    a, b = rows(tmp_path / "a"), rows(tmp_path / "b")
    assert [(r["step"], r.get("split")) for r in a] == [(r["step"], r.get("split")) for r in b]
    for ra, rb in zip(a, b):
        assert ra["loss"] == pytest.approx(rb["loss"], rel=1e-6, abs=1e-7), ra["step"]
        if ra.get("split") == "val":
            assert ra["l2"] == pytest.approx(rb["l2"], rel=1e-6)
    sa, sb = (load_checkpoint(tmp_path / r / "checkpoints" / "best.pt") for r in ("a", "b"))
    assert sa["best_val"]["step"] == sb["best_val"]["step"]


def test_tensorboard_events_equal_metrics_jsonl(world, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from vlp.train.train import train

    cfg = cfg_for(world, train={"max_steps": 4, "val_every": 2, "val_samples": 2})
    train(cfg, tmp_path / "run", progress=False)
    acc = EventAccumulator(str(tmp_path / "run" / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    tr, val = rows(tmp_path / "run", "train"), rows(tmp_path / "run", "val")
    want = {f"train/{k}" for k in tr[0] if k not in ("step", "epoch")} | {"train/step_time_s"}
    want |= {f"val/{k}" for k in val[0] if k not in ("step", "epoch", "split", "samples", "best")}
    assert want == tags, want ^ tags
    for prefix, recs in (("train", tr), ("val", val)):
        for key in [t.split("/", 1)[1] for t in tags if t.startswith(prefix + "/") and t != "train/step_time_s"]:
            events = acc.Scalars(f"{prefix}/{key}")
            assert [e.step for e in events] == [r["step"] for r in recs]
            np.testing.assert_allclose([e.value for e in events], [r[key] for r in recs], rtol=1e-6)  # float32 events
    assert all(e.value > 0 for e in acc.Scalars("train/step_time_s"))


def test_without_the_tensorboard_package_one_warning_and_metrics_only(world, tmp_path, monkeypatch, log_records):
    from vlp.train.train import train

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import raises ImportError
    train(cfg_for(world, train={"max_steps": 2}), tmp_path / "run", progress=False)
    warnings = [r for r in log_records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "tensorboard" in warnings[0].getMessage()
    assert not (tmp_path / "run" / "tb").exists() and len(rows(tmp_path / "run")) == 2


def test_train_config_file_is_recorded_and_kept_on_resume(world, tmp_path, capsys):
    from data.io import sha256_file

    f = tmp_path / "exp.json"
    f.write_text(json.dumps({"train": {"lr": 1e-3, "max_steps": 2, "tensorboard": False}, "model": {"planner_ffn": 48}}))
    out = tmp_path / "run"
    base = ["train", "--dataroot", str(world[0]), "--work", str(world[1]), "--lm", "fake", "--preset", "tiny",
            "--out", str(out), "--no-progress"]
    assert cli.main([*base, "--config", str(f), "--set", "train.seed=3"]) == 0
    doc = json.loads((out / "config.json").read_text())
    assert (doc["train"]["lr"], doc["train"]["seed"], doc["model"]["planner_ffn"]) == (1e-3, 3, 48)
    assert doc["_run"]["config_file"] == {"path": str(f.resolve()), "sha256": sha256_file(f)}
    assert doc["_run"]["preset"] == "tiny" and doc["_run"]["set"] == ["train.seed=3"]
    assert cli.main([*base, "--resume", "--max-steps", "3"]) == 0
    assert json.loads((out / "config.json").read_text())["_run"]["config_file"]["sha256"] == sha256_file(f)
    capsys.readouterr()
    assert cli.main([*base, "--resume", "--config", str(f)]) == 2
    assert "--config applies to a new run" in capsys.readouterr().err


def test_a_given_checkpoint_is_what_predict_and_evaluate_load(world, tmp_path, capsys):
    """best.pt (the val pass at step 4 = the end of epoch 1) predicts as epoch-001.pt does, not as last.pt
    (step 6); a damaged checkpoint given to `evaluate --checkpoint` is refused before use, in one line.
    (The evaluation's own outputs under --checkpoint: tests/test_evaluate.py.)"""
    from vlp.train.infer import predict

    out = tmp_path / "run"
    assert cli.main(["train", "--dataroot", str(world[0]), "--work", str(world[1]), "--lm", "fake", "--preset", "tiny",
                     "--out", str(out), "--no-progress", "--max-steps", "6", "--set", "train.val_every=4",
                     "--set", "train.val_samples=2", "--set", "train.tensorboard=false"]) == 0
    ck = out / "checkpoints"
    best, epoch1, last = (predict(out, "val", progress=False, checkpoint=ck / n)["traj"]
                          for n in ("best.pt", "epoch-001.pt", "last.pt"))
    np.testing.assert_array_equal(best, epoch1)
    assert not np.array_equal(best, last)
    np.testing.assert_array_equal(predict(out, "val", progress=False)["traj"], last)  # the default: last.pt
    damaged = ck / "damaged.pt"
    data = bytearray((ck / "best.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    capsys.readouterr()
    assert cli.main(["evaluate", "--checkpoint", str(damaged), "--split", "val", "--plots", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and str(damaged) in err and "sha256 does not match" in err


def test_a_training_log_written_to_a_file_has_no_bar_spam(world, tmp_path):
    """`cli.py train ... 2>log`: stderr is not a terminal, so no tqdm bar (no carriage returns), only a few
    readable lines; the result stays on stdout; `-q` leaves warnings only."""
    argv = [sys.executable, "cli.py", "train", "--dataroot", str(world[0]), "--work", str(world[1]), "--lm", "fake",
            "--preset", "tiny", "--max-steps", "3", "--set", "train.tensorboard=false"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("VLP_PROGRESS") and k != "VLP_LOG_LEVEL"}
    env["OMP_NUM_THREADS"] = "1"
    for extra, name in (([], "run"), (["-q"], "quiet")):
        log = tmp_path / f"{name}.log"
        with open(log, "w") as err:
            res = subprocess.run([*argv, "--out", str(tmp_path / name), *extra], cwd=REPO, stdout=subprocess.PIPE,
                                 stderr=err, text=True, timeout=300, env=env)
        text = log.read_text()
        assert res.returncode == 0, text[-2000:]
        assert "\r" not in text and "\x1b" not in text
        assert "done: step 3/" in res.stdout
        lines = text.splitlines()
        if name == "run":
            assert any(ln.startswith("train: 8 samples") for ln in lines)  # the banner
            assert lines[-1].startswith("train: 3/3 step")  # one closing progress line
            assert len(lines) <= 6, lines
        else:
            assert lines == [], lines
