"""Training: the loss goes down, --resume is exact, the LM is never imported, inference is the
baseline's model, bad input gives clear errors and loses nothing, DDP runs on 2 CPU processes."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import cli
from vlp.core.errors import VLPError
from test_data import build_work, write_cache

REPO = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_work(tmp_path_factory.mktemp("train-world"))


def cfg_for(world, **changes):
    from vlp.model import config as C

    cfg = C.build("tiny", {"data": {"dataroot": str(world[0]), "work": str(world[1]), "lm": "fake"}})
    return C.apply(cfg, changes) if changes else cfg


def metrics(run) -> list[dict]:
    return [json.loads(line) for line in (Path(run) / "metrics.jsonl").read_text().splitlines()]


def test_the_loss_decreases_over_twenty_steps(world, tmp_path):
    from vlp.train.train import train

    cfg = cfg_for(world, train={"epochs": 5, "lr": 1e-3})  # 8 samples / batch 2 = 4 steps x 5 epochs
    out = train(cfg, tmp_path / "run", progress=False)
    rows = metrics(tmp_path / "run")
    assert out["step"] == 20 and [r["step"] for r in rows] == list(range(1, 21))
    first = np.mean([r["loss"] for r in rows[:4]])  # one epoch: the same 8 samples
    last = np.mean([r["loss"] for r in rows[-4:]])
    assert last < 0.8 * first, (first, last)
    assert all(k in rows[0] for k in ("loss_plan", "loss_occ", "loss_alp", "loss_slp", "lr", "samples_per_s"))
    run_cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert run_cfg["train"]["lr"] == 1e-3 and run_cfg["_run"]["text_dim"] == 16 and run_cfg["model"]["bev_channels"] == 32
    ckpts = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert ckpts == ["epoch-001.pt", "epoch-002.pt", "epoch-003.pt", "epoch-004.pt", "epoch-005.pt", "last.pt"]
    state = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    assert {"model", "losses", "optimizer", "scheduler", "rng", "step", "config"} <= set(state) and state["step"] == 20


def test_resume_takes_exactly_the_steps_of_an_uninterrupted_run(world, tmp_path):
    from vlp.train.train import train

    cfg = cfg_for(world, train={"epochs": 3, "max_steps": 6}, model={"dropout": 0.1})  # dropout: the RNG state matters
    train(cfg, tmp_path / "a", progress=False)
    cfg.train.max_steps = 3  # stop mid-epoch (4 steps per epoch) ...
    train(cfg, tmp_path / "b", progress=False)
    cfg.train.max_steps = 6  # ... and continue across the epoch boundary
    train(cfg, tmp_path / "b", resume=True, progress=False)
    a, b = metrics(tmp_path / "a"), metrics(tmp_path / "b")
    assert [r["step"] for r in b] == list(range(1, 7))
    for ra, rb in zip(a, b):
        assert ra["loss"] == pytest.approx(rb["loss"], rel=1e-6, abs=1e-7), (ra["step"], ra["loss"], rb["loss"])
        assert ra["lr"] == rb["lr"]


def test_a_second_run_into_the_same_folder_needs_resume(world, tmp_path):
    from vlp.train.train import train

    cfg = cfg_for(world, train={"max_steps": 1})
    train(cfg, tmp_path / "run", progress=False)
    with pytest.raises(VLPError, match="--resume"):
        train(cfg, tmp_path / "run", progress=False)


def test_the_inference_model_has_the_baselines_parameters(world, tmp_path):
    from vlp.train.infer import predict
    from vlp.model.model import DrivingModel, count_params
    from vlp.train.train import TrainModule, train

    cfg_vlp = cfg_for(world, train={"max_steps": 2})
    cfg_base = cfg_for(world, train={"max_steps": 2}, vlp={"mode": "none"})
    train(cfg_vlp, tmp_path / "vlp", progress=False)
    train(cfg_base, tmp_path / "base", progress=False)
    p_vlp = predict(tmp_path / "vlp", "val", progress=False)
    p_base = predict(tmp_path / "base", "val", progress=False)
    assert p_vlp["n_params"] == p_base["n_params"] == count_params(DrivingModel(cfg_base.model))
    assert count_params(TrainModule(cfg_vlp, 16)) > p_vlp["n_params"]  # the adapters exist only in training
    n = 4
    assert p_vlp["sample_token"] == [f"sample-{i:03d}" for i in range(8, 12)]
    assert p_vlp["traj"].shape == (n, 6, 2) and p_vlp["traj_all"].shape == (n, 3, 6, 2)
    np.testing.assert_array_equal(p_vlp["traj"], p_vlp["traj_all"][:, 2])  # the GT command (straight) is chosen
    assert p_vlp["occ_pred"].shape == p_vlp["occ_gt"].shape == (n, 5, 50, 25) and p_vlp["occ_gt"].dtype == bool
    assert p_vlp["latency_ms"] > 0


def test_training_never_imports_transformers(world, tmp_path):
    code = ("import sys, cli\n"
            f"rc = cli.main(['train', '--dataroot', {str(world[0])!r}, '--work', {str(world[1])!r}, '--lm', 'fake',"
            f" '--vlp', 'alp,slp', '--preset', 'tiny', '--out', {str(tmp_path / 'run')!r}, '--max-steps', '3', '--no-progress'])\n"
            "assert rc == 0, rc\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('transformers', 'sentence_transformers') or m.startswith('pipeline.lm'))\n"
            "print('IMPORTED', bad)\n")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "IMPORTED []" in res.stdout
    assert len(metrics(tmp_path / "run")) == 3


def test_a_nan_loss_stops_training_says_the_step_and_keeps_the_last_good_checkpoint(world, tmp_path, monkeypatch):
    import vlp.train.train as T

    cfg = cfg_for(world, train={"batch_size": 4, "epochs": 3})  # 2 steps per epoch: a checkpoint at step 2
    real = T.planning_loss
    calls = {"n": 0}

    def poisoned(*a):
        calls["n"] += 1
        loss = real(*a)
        return loss * float("nan") if calls["n"] == 3 else loss

    monkeypatch.setattr(T, "planning_loss", poisoned)
    with pytest.raises(VLPError, match=r"not finite at step 3 .*last good checkpoint .*last\.pt \(step 2\) kept"):
        T.train(cfg, tmp_path / "run", progress=False)
    state = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    assert state["step"] == 2
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())
    assert [r["step"] for r in metrics(tmp_path / "run")] == [1, 2]


def train_cli(world, out, *extra):
    return ["train", "--dataroot", str(world[0]), "--work", str(world[1]), "--preset", "tiny", "--out", str(out),
            "--no-progress", *extra]


def test_resume_with_an_lm_of_another_dim_is_a_clear_error(world, tmp_path, capsys):
    texts = __import__("pyarrow.parquet").parquet.read_table(world[1] / "prompts" / "prompts.parquet").column("text").to_pylist()
    write_cache(world[1], "fake8", texts, 8)
    assert cli.main(train_cli(world, tmp_path / "run", "--lm", "fake", "--max-steps", "1")) == 0
    before = (tmp_path / "run" / "checkpoints" / "last.pt").read_bytes()
    assert cli.main(train_cli(world, tmp_path / "run", "--lm", "fake8", "--max-steps", "2", "--resume")) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "fake8" in err and "8" in err and "16" in err
    assert (tmp_path / "run" / "checkpoints" / "last.pt").read_bytes() == before  # nothing lost


def test_missing_embeddings_and_bad_overrides_reach_the_user_as_one_line(world, tmp_path, capsys):
    assert cli.main(train_cli(world, tmp_path / "r1", "--lm", "no-such-lm")) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "cli.py embed" in err and "no-such-lm" in err
    assert cli.main(train_cli(world, tmp_path / "r2", "--lm", "fake", "--set", "model.bev_chanels=3")) == 2
    assert "unknown config key model.bev_chanels" in capsys.readouterr().err
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()


def test_ddp_on_two_cpu_processes(world, tmp_path):  # ~10 s quiet, ~27 s on a loaded 2-core machine
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "cli.py",
           *train_cli(world, out, "--lm", "fake", "--max-steps", "3", "--set", "vlp.gather=true",
                      "--set", "train.val_every=2", "--set", "train.val_samples=2")]
    env = dict(os.environ, OMP_NUM_THREADS="1")  # 2 processes on 2 cores
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = metrics(out)
    assert [(r["step"], r.get("split")) for r in rows] == [(1, None), (2, None), (2, "val"), (3, None)]  # rank 0 logs;
    # 8 samples / (2 ranks x batch 2) = 2 steps per epoch; the val pass runs on every rank, rank 0 writes
    assert len(list((out / "tb").glob("events.out.tfevents.*"))) == 1 and (out / "checkpoints" / "best.pt").exists()
    state = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert state["world_size"] == 2 and state["step"] == 3 and len(state["rng"]) == 2
    assert json.loads((out / "config.json").read_text())["_run"]["steps_per_epoch"] == 2


def test_cli_resume_accepts_the_runs_own_flags_and_rejects_changed_ones(world, tmp_path, capsys):
    base = train_cli(world, tmp_path / "run", "--lm", "fake", "--vlp", "alp,slp", "--seed", "0")
    assert cli.main(base + ["--max-steps", "1"]) == 0
    assert cli.main(base + ["--max-steps", "2", "--resume"]) == 0  # as the demo reruns its command
    assert [r["step"] for r in metrics(tmp_path / "run")] == [1, 2]
    capsys.readouterr()
    assert cli.main(base + ["--max-steps", "3", "--resume", "--seed", "5"]) == 2
    assert "--seed 5 (the run has 0)" in capsys.readouterr().err


@pytest.mark.parametrize("precision", ["fp32", "fp16"])
def test_each_precision_trains_and_is_recorded_in_the_run(world, tmp_path, precision):
    """fp32 (no autocast) and fp16 (autocast + GradScaler; on CPU here, the same code as CUDA AMP);
    bf16 (the CPU default where native) is what the other tests run."""
    from vlp.train.train import train

    cfg = cfg_for(world, train={"epochs": 2, "lr": 1e-3, "precision": precision})
    out = train(cfg, tmp_path / "run", progress=False)
    assert out["step"] == 8 and np.isfinite(out["losses"]["loss"])
    state = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    assert state["precision"] == precision
    assert ("scale" in state["scaler"]) == (precision == "fp16")  # the GradScaler's state, resumed with the run
    assert json.loads((tmp_path / "run" / "config.json").read_text())["_run"]["precision"] == precision


@pytest.mark.slow  # ~2 min of compilation on 2 cores (4.7 min under load): run with -m slow
def test_a_compiled_training_step_matches_the_eager_loss_and_resumes(world, tmp_path):
    """train.compile (on in the small / base presets): the same losses as eager to bf16 rounding, and
    --resume works from the checkpoint of the compiled run (the weights are the eager module's)."""
    from vlp.train.train import train

    cfg = cfg_for(world, train={"epochs": 1, "max_steps": 2, "compile": True})
    train(cfg, tmp_path / "compiled", progress=False)
    eager = cfg_for(world, train={"epochs": 1, "max_steps": 2})
    train(eager, tmp_path / "eager", progress=False)
    a, b = metrics(tmp_path / "compiled"), metrics(tmp_path / "eager")
    assert [r["step"] for r in a] == [1, 2]
    assert a[0]["loss"] == pytest.approx(b[0]["loss"], rel=0.02)  # step 1: the same weights and batch
    cfg.train.max_steps = 3
    out = train(cfg, tmp_path / "compiled", resume=True, progress=False)
    assert out["step"] == 3


def test_the_run_records_its_embeddings_and_resume_refuses_other_vectors(world, tmp_path):
    """RUN/embeddings.json names the cache the run trained on (its key covers the LM's compute dtype: minilm
    in bf16 and in fp32 are different vectors under one LM name); a resume on another cache is refused."""
    import shutil

    from vlp.train.train import train

    work = tmp_path / "work"
    shutil.copytree(world[1], work)
    man = work / "embeddings" / "fake" / "manifest.json"
    m = json.loads(man.read_text())
    man.write_text(json.dumps({**m, "cache_key": "a" * 64, "compute_dtype": "fp32"}))
    run = tmp_path / "run"
    train(cfg_for(world, data={"work": str(work)}, train={"max_steps": 1}), run, progress=False)
    assert json.loads((run / "embeddings.json").read_text()) == {
        "lm": "fake", "cache_key": "a" * 64, "compute_dtype": "fp32", "dtype": "float32"}
    train(cfg_for(world, data={"work": str(work)}, train={"max_steps": 2}), run, resume=True, progress=False)  # same cache
    man.write_text(json.dumps({**m, "cache_key": "b" * 64, "compute_dtype": "bf16"}))
    before = (run / "checkpoints" / "last.pt").read_bytes()
    with pytest.raises(VLPError, match=r"trained on fake cache aaaaaaaaaaaa \(computed in fp32, stored float32\), but "
                                       r"fake's cache is now fake cache bbbbbbbbbbbb \(computed in bf16"):
        train(cfg_for(world, data={"work": str(work)}, train={"max_steps": 3}), run, resume=True, progress=False)
    assert (run / "checkpoints" / "last.pt").read_bytes() == before  # nothing lost
    # a run without VLP reads no embeddings and records none
    train(cfg_for(world, vlp={"mode": "none"}, train={"max_steps": 1}), tmp_path / "plain", progress=False)
    assert not (tmp_path / "plain" / "embeddings.json").exists()
