"""Config files (`train --config PATH`), the order of the config sources, and range-checked values.

A `--config` file is any JSON file nested as the presets are, listing only what it changes; it is
read by the presets' own reader and checked by the same code, so an unknown key or a wrong type
names the file and the key. Every numeric field has a range that every source is checked against.
"""
from __future__ import annotations

import dataclasses
import json

import pytest

import cli
from vlp.model import config as C
from vlp.core.errors import VLPError


def write(path, doc) -> str:
    path.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
    return str(path)


def test_a_config_file_sits_between_the_preset_and_the_flags(tmp_path):
    f = write(tmp_path / "exp.json", {"_comment": "notes are ignored", "model": {"bev_channels": 48, "planner_heads": 4},
                                      "train": {"lr": 1e-3, "batch_size": 3}, "vlp": {"mode": "alp"}})
    cfg = C.build("tiny", config_file=f)
    assert cfg.model.bev_channels == 48 and cfg.train.lr == 1e-3 and cfg.vlp.mode == "alp"
    assert cfg.model.image_h == 72  # the preset's, the file does not list it
    assert cfg.train.epochs == 2  # the preset's over the default 12
    # explicit flags beat the file, --set beats both
    cfg = C.build("tiny", {"train": {"batch_size": 5}}, ["train.lr=5e-4", "train.batch_size=7"], config_file=f)
    assert (cfg.train.batch_size, cfg.train.lr) == (7, 5e-4)
    cfg = C.build("tiny", {"train": {"batch_size": 5}}, config_file=f)
    assert cfg.train.batch_size == 5
    # no preset: the file over the defaults
    assert C.build(None, config_file=f).model.image_h == C.ModelConfig().image_h


@pytest.mark.parametrize("doc, words", [
    ({"train": {"lr_max": 1}}, "unknown config key train.lr_max"),
    ({"trian": {"lr": 1}}, "unknown config section 'trian'"),
    ({"model": {"bev_channels": "wide"}}, "model.bev_channels: expected an integer"),
    ({"train": {"compile": 1}}, "train.compile: expected true/false"),
    ({"model": {"x_range": "far"}}, "model.x_range: expected a list of numbers"),
    ({"model": 3}, "config section 'model' must be an object"),
    ({"train": {"lr": -1}}, "train.lr: must be > 0"),
    ("[1, 2]", "expected a JSON object of sections"),
    ("{\"train\": {", "is not valid JSON"),
])
def test_a_bad_config_file_is_one_error_naming_the_file_and_the_key(tmp_path, doc, words):
    f = write(tmp_path / "bad.json", doc)
    with pytest.raises(VLPError) as e:
        C.build("tiny", config_file=f)
    msg = str(e.value)
    assert words in msg and str(f) in msg and "\n" not in msg


def test_a_missing_config_file_is_named(tmp_path):
    with pytest.raises(VLPError, match=f"config file {tmp_path / 'none.json'} does not exist"):
        C.build("tiny", config_file=tmp_path / "none.json")


def test_presets_and_config_files_are_read_by_one_reader(tmp_path, monkeypatch):
    seen = []
    real = C.read_config_file
    monkeypatch.setattr(C, "read_config_file", lambda p: seen.append(str(p)) or real(p))
    C.build("tiny", config_file=write(tmp_path / "x.json", {"train": {"seed": 3}}))
    assert seen == [str(C.PRESET_DIR / "tiny.json"), str(tmp_path / "x.json")]


@pytest.mark.parametrize("item, words", [
    ("train.lr=-1", "train.lr: must be > 0, got -1.0"),
    ("train.batch_size=0", "train.batch_size: must be >= 1, got 0"),
    ("train.val_every=-5", "train.val_every: must be >= 0"),
    ("model.dropout=1.5", "model.dropout: must be in [0, 1]"),
    ("train.grad_clip=NaN", "train.grad_clip: must be a finite number"),
    ("vlp.w_alp=-Infinity", "vlp.w_alp: must be a finite number"),
    ("model.history=-1", "model.history: must be >= 0"),
])
def test_set_numeric_overrides_are_range_checked(item, words):
    with pytest.raises(VLPError) as e:
        C.build("tiny", set_items=[item])
    assert str(e.value).startswith("--set: ") and words in str(e.value)


def test_every_numeric_field_has_a_range_and_every_range_a_field():
    numeric = {f"{s}.{f.name}" for s, cls in C.SECTIONS.items() for f in dataclasses.fields(cls)
               if isinstance(getattr(cls(), f.name), (int, float)) and not isinstance(getattr(cls(), f.name), bool)}
    assert numeric == set(C.RANGES)
    for name in ("tiny", "small", "base"):  # the presets and the defaults are in range
        C.build(name)


def test_cli_range_errors_are_one_line_exit_2(tmp_path, capsys):
    rc = cli.main(["train", "--dataroot", "d", "--work", "w", "--out", str(tmp_path / "r"), "--preset", "tiny",
                   "--set", "train.warmup_steps=-3"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "train.warmup_steps: must be >= 0, got -3" in err
    bad = write(tmp_path / "bad.json", {"train": {"epoch": 3}})
    rc = cli.main(["train", "--dataroot", "d", "--work", "w", "--out", str(tmp_path / "r"), "--config", bad])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and bad in err and "train.epoch" in err
