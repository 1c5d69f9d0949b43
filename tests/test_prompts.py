"""ALP / SLP prompts: templates (golden strings), variants, token budget, build and rebuild.

The tables are built here by hand with the columns of docs/contracts.md, so these tests do
not depend on the table builder; the end-to-end test uses the synthetic dataset fixture.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from vlp.core.contracts import prompt_key
from vlp.core.errors import VLPError
from pipeline import prompts as P

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- hand-built tables


def _f32(*shape):
    t = pa.float32()
    for d in reversed(shape):
        t = pa.list_(t, d)
    return t


SAMPLES_SCHEMA = pa.schema([
    ("sample_token", pa.string()), ("scene_token", pa.string()), ("scene_name", pa.string()),
    ("location", pa.string()), ("city", pa.string()), ("split", pa.string()), ("timestamp", pa.int64()),
    ("frame_idx", pa.int32()), ("ego_translation", pa.list_(pa.float64(), 3)),
    ("ego_rotation", pa.list_(pa.float64(), 4)), ("ego_fut_traj", _f32(6, 2)),
    ("ego_fut_mask", pa.list_(pa.bool_(), 6)), ("command", pa.string()), ("command_id", pa.int32()),
    ("fut_valid", pa.bool_()), ("ego_status", _f32(6)), ("prev_sample_token", pa.string()),
    ("next_sample_token", pa.string()),
])
AGENTS_SCHEMA = pa.schema(
    [("token", pa.string()), ("sample_token", pa.string()), ("instance_token", pa.string()),
     ("category", pa.string()), ("label", pa.string())]
    + [(c, pa.float32()) for c in ("x", "y", "z", "l", "w", "h", "yaw", "vx", "vy")]
    + [("num_lidar_pts", pa.int32()), ("num_radar_pts", pa.int32()), ("visibility", pa.string()),
       ("fut_traj", _f32(6, 2)), ("fut_yaw", _f32(6)), ("fut_mask", pa.list_(pa.bool_(), 6)),
       ("in_range", pa.bool_())]
)
LANES_SCHEMA = pa.schema([("token", pa.string()), ("sample_token", pa.string()), ("element_token", pa.string()),
                          ("kind", pa.string()), ("points", pa.list_(_f32(2)))])
CAMERAS_SCHEMA = pa.schema([
    ("sample_token", pa.string()), ("channel", pa.string()), ("sample_data_token", pa.string()),
    ("filename", pa.string()), ("width", pa.int32()), ("height", pa.int32()), ("intrinsic", _f32(9)),
    ("sensor2ego_translation", _f32(3)), ("sensor2ego_rotation", _f32(4)), ("cam2ego", _f32(16)),
])

CMD_ID = {"right": 0, "left": 1, "straight": 2}


def sample_row(token, scene="scene-0001", city="singapore", split="train", traj=None, mask=None,
               command="straight", speed=4.3):
    traj = np.zeros((6, 2)) if traj is None else np.asarray(traj, float)
    mask = [True] * 6 if mask is None else mask
    return {
        "sample_token": token, "scene_token": "sc-" + scene, "scene_name": scene,
        "location": "singapore-onenorth" if city == "singapore" else "boston-seaport", "city": city,
        "split": split, "timestamp": 1_000_000, "frame_idx": 0, "ego_translation": [0.0, 0.0, 0.0],
        "ego_rotation": [1.0, 0.0, 0.0, 0.0], "ego_fut_traj": traj.tolist(), "ego_fut_mask": mask,
        "command": command, "command_id": CMD_ID.get(command, 2), "fut_valid": all(mask),
        "ego_status": [speed, 0.0, 0.0, 0.0, 0.0, speed], "prev_sample_token": "", "next_sample_token": "",
    }


def agent_row(token, sample, label, x, y, l=4.5, w=1.9, h=1.7, yaw=0.0, traj=None, mask=None, in_range=True,
              category=None):
    traj = np.tile([x, y], (6, 1)) if traj is None else np.asarray(traj, float)
    mask = [True] * 6 if mask is None else mask
    return {
        "token": token, "sample_token": sample, "instance_token": "i-" + token,
        "category": category or f"vehicle.{label}", "label": label, "x": x, "y": y, "z": 0.5, "l": l, "w": w,
        "h": h, "yaw": yaw, "vx": 0.0, "vy": 0.0, "num_lidar_pts": 10, "num_radar_pts": 1, "visibility": "4",
        "fut_traj": traj.tolist(), "fut_yaw": [yaw] * 6, "fut_mask": mask, "in_range": in_range,
    }


def lane_row(sample, element, kind, points):
    return {"token": f"{sample}/{element}", "sample_token": sample, "element_token": element, "kind": kind,
            "points": [list(map(float, p)) for p in points]}


def write_tables(work: Path, samples, agents, lanes, cameras=(), tag="v1", row_group_size=None):
    """Write WORK/tables/*.parquet + manifest.json the way the table builder does."""
    d = Path(work) / "tables"
    d.mkdir(parents=True, exist_ok=True)
    from data.tables.config import FORMAT_VERSION
    from vlp.core.fileio import sha256_file, write_parquet

    entries = {}
    for name, rows, schema in (("samples", samples, SAMPLES_SCHEMA), ("agents", agents, AGENTS_SCHEMA),
                               ("lanes", lanes, LANES_SCHEMA), ("cameras", list(cameras), CAMERAS_SCHEMA)):
        t = pa.Table.from_pylist(list(rows), schema=schema)
        write_parquet(d / f"{name}.parquet", t, row_group_size=row_group_size)
        entries[name] = {"file": f"{name}.parquet", "rows": t.num_rows, "sha256": sha256_file(d / f"{name}.parquet")}
    (d / "manifest.json").write_text(json.dumps({"format": FORMAT_VERSION, "kind": "tables", "tag": tag,
                                                 "tables": entries}))
    return d


EGO_TRAJ = [(2.1, 0.0), (4.3, 0.1), (6.4, 0.3), (8.6, 0.6), (10.7, 1.0), (12.9, 1.5)]
CAR_TRAJ = [(12.94, -4.36), (13.54, -4.26), (14.14, -4.16), (14.74, -4.06), (15.34, -3.96), (15.94, -3.86)]


def fixture_rows():
    """One hand-built sample: a moving car, a static pedestrian with 3 known steps, a cone with a gap,
    a barrier out of range and an unlabelled animal (neither gets a prompt), two map elements."""
    s = [sample_row("s1", traj=EGO_TRAJ, command="left", speed=4.25)]
    a = [
        agent_row("car1", "s1", "car", 12.34, -4.46, 4.63, 1.94, 1.71, np.radians(12.2), traj=CAR_TRAJ),
        agent_row("ped1", "s1", "pedestrian", 4.2, -3.1, 0.7, 0.6, 1.8, np.radians(-90.4),
                  mask=[True, True, True, False, False, False]),
        agent_row("cone1", "s1", "traffic_cone", -2.0, 7.0, 0.4, 0.4, 1.0, 0.0,
                  traj=[(-2.0, 7.1), (0, 0), (-2.0, 7.3), (0, 0), (0, 0), (0, 0)],
                  mask=[True, False, True, False, False, False]),
        agent_row("bar1", "s1", "barrier", 40.0, 0.0, in_range=False),
        agent_row("dog1", "s1", "", 3.0, 3.0, category="animal"),
    ]
    ln = [
        lane_row("s1", "ld1", "lane_divider", [(-10.0, -4.3), (2.0, -4.3), (5.0, -4.4), (12.3, -4.5)]),
        lane_row("s1", "pc1", "ped_crossing", [(20, -5), (24, -5), (24, 5), (20, 5), (20, -5)]),
    ]
    return s, a, ln


def rendered(variants=P.VARIANTS, rows=None):
    s, a, ln = rows or fixture_rows()
    samples = pa.Table.from_pylist(s, schema=SAMPLES_SCHEMA)
    agents = pa.Table.from_pylist(a, schema=AGENTS_SCHEMA)
    lanes = pa.Table.from_pylist(ln, schema=LANES_SCHEMA)
    samples, agents, lanes, _ = P.select_rows(samples, agents, lanes, "all")
    cfg = P.PromptConfig(variants=variants)
    tables = [t for *_, t, _p in P.render_prompts(samples, agents, lanes, cfg)]
    t = pa.concat_tables(tables)
    return dict(zip(t.column("key").to_pylist(), t.column("text").to_pylist())), t


# ----------------------------------------------------------------------------- golden strings

GOLDEN = {
    "alp/ego/full/s1": "the ego car, 4.1x1.9x1.6 m at the origin, moves 2.1,0.0 4.3,0.1 6.4,0.3 8.6,0.6 10.7,1.0 12.9,1.5",
    "alp/ego/no-label/s1": "an object, 4.1x1.9x1.6 m at the origin, moves 2.1,0.0 4.3,0.1 6.4,0.3 8.6,0.6 10.7,1.0 12.9,1.5",
    "alp/ego/no-bbox/s1": "the ego car, moves 2.1,0.0 4.3,0.1 6.4,0.3 8.6,0.6 10.7,1.0 12.9,1.5",
    "alp/ego/no-traj/s1": "the ego car, 4.1x1.9x1.6 m at the origin",
    "alp/fg/full/car1": "a car at 12.3,-4.5 size 4.6x1.9x1.7 heading 12° moves 0.6,0.1 1.2,0.2 1.8,0.3 2.4,0.4 3.0,0.5 3.6,0.6",
    "alp/fg/no-label/car1": "an object at 12.3,-4.5 size 4.6x1.9x1.7 heading 12° moves 0.6,0.1 1.2,0.2 1.8,0.3 2.4,0.4 3.0,0.5 3.6,0.6",
    "alp/fg/no-bbox/car1": "a car moves 0.6,0.1 1.2,0.2 1.8,0.3 2.4,0.4 3.0,0.5 3.6,0.6",
    "alp/fg/no-traj/car1": "a car at 12.3,-4.5 size 4.6x1.9x1.7 heading 12°",
    "alp/fg/full/ped1": "a pedestrian at 4.2,-3.1 size 0.7x0.6x1.8 heading -90° static",
    "alp/fg/full/cone1": "a traffic cone at -2.0,7.0 size 0.4x0.4x1.0 heading 0° moves 0.0,0.1 ? 0.0,0.3",
    "alp/lane/full/s1/ld1": "a lane divider through -10.0,-4.3 -2.6,-4.3 4.9,-4.4 12.3,-4.5",
    "alp/lane/no-label/s1/ld1": "a map element through -10.0,-4.3 -2.6,-4.3 4.9,-4.4 12.3,-4.5",
    "alp/lane/no-bbox/s1/ld1": "a lane divider",
    "alp/lane/full/s1/pc1": "a pedestrian crossing through 20.0,-5.0 24.0,-2.0 24.0,5.0 20.0,2.0",
    "slp/ego/full/s1": "the ego car will turn left, speed 4.3 m/s, moves 2.1,0.0 4.3,0.1 6.4,0.3 8.6,0.6 10.7,1.0 12.9,1.5",
    "slp/ego/no-command/s1": "the ego car, speed 4.3 m/s, moves 2.1,0.0 4.3,0.1 6.4,0.3 8.6,0.6 10.7,1.0 12.9,1.5",
    "slp/ego/no-traj/s1": "the ego car will turn left",
}


def test_golden_prompt_strings_for_a_hand_built_sample():
    texts, _ = rendered()
    for key, want in GOLDEN.items():
        assert texts[key] == want, key


def test_a_kind_without_the_dropped_field_repeats_its_full_text():
    texts, _ = rendered()
    assert texts["alp/fg/no-command/car1"] == texts["alp/fg/full/car1"]
    assert texts["alp/ego/no-command/s1"] == texts["alp/ego/full/s1"]
    assert texts["alp/lane/no-traj/s1/ld1"] == texts["alp/lane/full/s1/ld1"]
    assert texts["alp/lane/no-command/s1/ld1"] == texts["alp/lane/full/s1/ld1"]
    assert texts["slp/ego/no-label/s1"] == texts["slp/ego/full/s1"]
    assert texts["slp/ego/no-bbox/s1"] == texts["slp/ego/full/s1"]


def test_every_prompt_exists_for_every_variant_and_only_for_wanted_agents():
    texts, t = rendered()
    tokens = {k.split("/", 3)[3] for k in texts}
    assert tokens == {"s1", "car1", "ped1", "cone1", "s1/ld1", "s1/pc1"}  # no barrier (out of range), no dog
    kinds = {("alp", "ego"): 1, ("alp", "fg"): 3, ("alp", "lane"): 2, ("slp", "ego"): 1}
    for v in P.VARIANTS:
        for (par, kind), n in kinds.items():
            assert sum(k.startswith(prompt_key(par, kind, v, "")) for k in texts) == n
    assert len(set(t.column("key").to_pylist())) == t.num_rows
    assert set(t.column("city").to_pylist()) == {"singapore"} and set(t.column("split").to_pylist()) == {"train"}


# the field groups of every full prompt of the hand-built sample: group -> (its text, what replaces it)
EGO_TRAJ_TEXT = ", moves 2.1,0.0 4.3,0.1 6.4,0.3 8.6,0.6 10.7,1.0 12.9,1.5"
FIELDS = {
    "alp/ego/s1": {"label": ("the ego car", "an object"), "bbox": (", 4.1x1.9x1.6 m at the origin", ""),
                   "traj": (EGO_TRAJ_TEXT, "")},
    "alp/fg/car1": {"label": ("a car", "an object"), "bbox": (" at 12.3,-4.5 size 4.6x1.9x1.7 heading 12°", ""),
                    "traj": (" moves 0.6,0.1 1.2,0.2 1.8,0.3 2.4,0.4 3.0,0.5 3.6,0.6", "")},
    "alp/fg/ped1": {"label": ("a pedestrian", "an object"), "bbox": (" at 4.2,-3.1 size 0.7x0.6x1.8 heading -90°", ""),
                    "traj": (" static", "")},
    "alp/fg/cone1": {"label": ("a traffic cone", "an object"),
                     "bbox": (" at -2.0,7.0 size 0.4x0.4x1.0 heading 0°", ""), "traj": (" moves 0.0,0.1 ? 0.0,0.3", "")},
    "alp/lane/s1/ld1": {"label": ("a lane divider", "a map element"),
                        "bbox": (" through -10.0,-4.3 -2.6,-4.3 4.9,-4.4 12.3,-4.5", "")},
    "alp/lane/s1/pc1": {"label": ("a pedestrian crossing", "a map element"),
                        "bbox": (" through 20.0,-5.0 24.0,-2.0 24.0,5.0 20.0,2.0", "")},
    "slp/ego/s1": {"subject": ("the ego car", "the ego car"), "command": (" will turn left", ""), "traj": (", speed 4.3 m/s" + EGO_TRAJ_TEXT, "")},
}


@pytest.mark.parametrize("variant", ["no-label", "no-bbox", "no-traj", "no-command"])
def test_each_variant_drops_exactly_its_field_group(variant):
    texts, t = rendered()
    group = P.DROPS[variant]
    n_tok = dict(zip(t.column("key").to_pylist(), t.column("clip_tokens").to_pylist()))
    for name, fields in FIELDS.items():
        par, kind, tok = name.split("/", 2)
        full, got = texts[prompt_key(par, kind, "full", tok)], texts[prompt_key(par, kind, variant, tok)]
        assert "".join(text for text, _ in fields.values()) == full  # the groups make up the whole text
        want = "".join(repl if g == group else text for g, (text, repl) in fields.items())
        assert got == want, (name, variant)
        assert (got == full) == (group not in fields)
        assert n_tok[prompt_key(par, kind, variant, tok)] <= n_tok[prompt_key(par, kind, "full", tok)]


def test_numbers_round_half_away_from_zero_and_never_print_minus_zero():
    assert P.fmt1([0.25, -0.25, 1.85, -0.04, 0.0, 12.349, -7.05]).to_pylist() == [
        "0.3", "-0.3", "1.9", "0.0", "0.0", "12.3", "-7.1"]
    assert P.fmt_deg(np.radians([0.4, -0.6, 180.0, -180.0, 359.6, 90.5])).to_pylist() == [
        "0", "-1", "180", "180", "0", "91"]


def test_offsets_add_up_to_the_rounded_future_positions():
    texts, _ = rendered()
    # car at 12.3,-4.5 (rounded from 12.34,-4.46); first future point 12.94,-4.36 rounds to 12.9,-4.4:
    # printed offset 0.6,0.1 = 12.9-12.3, -4.4-(-4.5)
    assert " moves 0.6,0.1 " in texts["alp/fg/full/car1"]


def test_text_hash_is_sha256_of_the_utf8_text():
    import hashlib

    _, t = rendered()
    for text, h in zip(t.column("text").to_pylist(), t.column("text_hash").to_pylist()):
        assert h == hashlib.sha256(text.encode("utf-8")).hexdigest()


def test_text_hash_is_stable_across_processes():
    _, t = rendered(variants=("full",))
    here = dict(zip(t.column("key").to_pylist(), t.column("text_hash").to_pylist()))
    code = ("import json, sys; sys.path.insert(0, 'tests'); import test_prompts as T; _, t = T.rendered(('full',)); "
            "print(json.dumps(dict(zip(t.column('key').to_pylist(), t.column('text_hash').to_pylist()))))")
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         check=True)
    assert json.loads(out.stdout) == here


# ----------------------------------------------------------------------------- CLIP token budget


def _random_rows(n, seed=0):
    """Agents and samples spread over VAD's range, with fast movers, partial futures, all labels."""
    rng = np.random.default_rng(seed)
    labels = list(P.LABEL_PHRASES)
    s = [sample_row(f"s{i}", traj=np.cumsum(rng.normal([6, 0], [4, 1.5], (6, 2)), axis=0),
                    mask=list(rng.random(6) > 0.1), command=["left", "right", "straight"][i % 3],
                    speed=float(rng.uniform(0, 16))) for i in range(n // 10)]
    a = []
    for i in range(n):
        x, y = rng.uniform(-30, 30), rng.uniform(-15, 15)
        v = rng.normal(0, 8, 2) * (rng.random() > 0.4)
        traj = np.array([x, y]) + np.arange(1, 7)[:, None] * 0.5 * v
        a.append(agent_row(f"a{i}", f"s{i % len(s)}", labels[i % len(labels)], x, y, *rng.uniform(0.3, 12, 3),
                           yaw=rng.uniform(-np.pi, np.pi), traj=traj, mask=list(rng.random(6) > 0.15)))
    ln = []
    kinds = list(P.LANE_PHRASES)
    for i in range(n // 2):
        k = rng.integers(2, 12)
        pts = np.cumsum(rng.normal(0, 6, (k, 2)), axis=0).clip([-30, -15], [30, 15])
        ln.append(lane_row(f"s{i % len(s)}", f"e{i}", kinds[i % 4], pts))
    return s, a, ln


def test_token_count_matches_the_real_clip_tokenizer():
    from pipeline.tokenizers import load_clip_tokenizer

    tok = load_clip_tokenizer()
    _, t = rendered(rows=_random_rows(300))
    texts = t.column("text").to_pylist()
    _, real, _ = tok.encode_batch(texts)  # ids incl. start/end, before truncation
    assert t.column("clip_tokens").to_pylist() == real
    assert P.estimate_clip_tokens(t.column("text")).tolist() == real


def test_an_agent_or_ego_without_any_future_step_says_future_unknown():
    s = [sample_row("s1", mask=[False] * 6), sample_row("s2")]
    a = [agent_row("gone", "s1", "car", 5.0, 1.0, mask=[False] * 6), agent_row("here", "s2", "car", 5.0, 1.0)]
    texts, t = rendered(rows=(s, a, []))
    assert texts["alp/fg/full/gone"] == "a car at 5.0,1.0 size 4.5x1.9x1.7 heading 0° future unknown"
    assert texts["alp/ego/full/s1"] == "the ego car, 4.1x1.9x1.6 m at the origin, future unknown"
    assert texts["slp/ego/full/s1"] == "the ego car will go straight, speed 4.3 m/s, future unknown"
    assert texts["alp/fg/full/here"].endswith(" static")
    assert t.num_rows == 5 * (2 + 2 + 2)


def _tenths_ref(v) -> int:
    v = float(np.float32(v))  # the tables hold float32
    t = int(np.floor(abs(v) * 10 + 0.5))
    return -t if v < 0 else t


def _fmt_ref(t: int) -> str:
    return f"{'-' if t < 0 else ''}{abs(t) // 10}.{abs(t) % 10}"


def _fg_traj_ref(row, steps) -> str:
    """Reference (plain Python, row by row) of a foreground trajectory phrase."""
    xt, yt = _tenths_ref(row["x"]), _tenths_ref(row["y"])
    sel = [(row["fut_traj"][k], row["fut_mask"][k]) for k in steps]
    valid = [m for _, m in sel]
    if not any(valid):
        return " future unknown"
    last = max(i for i, m in enumerate(valid) if m)
    offs = [(_tenths_ref(p[0]) - xt, _tenths_ref(p[1]) - yt) if m else None for p, m in sel[: last + 1]]
    if all(o == (0, 0) for o in offs if o is not None):
        return " static"
    head = " moves each 1 s" if len(steps) == 3 else " moves"
    return head + "".join(" ?" if o is None else f" {_fmt_ref(o[0])},{_fmt_ref(o[1])}" for o in offs)


def test_every_foreground_trajectory_matches_a_row_by_row_reference():
    s, a, ln = _random_rows(3000, seed=3)
    texts, t = rendered(rows=(s, a, ln), variants=("full", "no-bbox"))
    n_tok = dict(zip(t.column("key").to_pylist(), t.column("clip_tokens").to_pylist()))
    n_coarse = 0
    for row in a:
        if not row["in_range"] or not row["label"]:
            continue
        full = texts[f"alp/fg/full/{row['token']}"]
        head = full[: full.index(" heading ")]
        bbox_end = full.index("°") + 1
        fine, coarse = _fg_traj_ref(row, range(6)), _fg_traj_ref(row, [1, 3, 5])
        fine_tokens = int(P.estimate_clip_tokens(pa.array([full[:bbox_end] + fine]))[0])
        want = fine if fine_tokens <= 76 else coarse  # 0.5 s steps unless over budget
        n_coarse += want is coarse and fine != coarse
        assert full[bbox_end:] == want, (row["token"], full)
        assert texts[f"alp/fg/no-bbox/{row['token']}"] == full[: head.index(" at ")] + want
        assert n_tok[f"alp/fg/full/{row['token']}"] < 77
    assert n_coarse > 50  # the fallback was exercised


def test_a_build_from_multi_chunk_tables_equals_the_in_memory_render(tmp_path):
    """Tables read back in many chunks (row groups) give the same prompts as one-chunk tables
    (row selection must not mix up nested columns across chunks)."""
    rows = _random_rows(2000, seed=7)
    texts, _ = rendered(rows=rows)
    work = tmp_path / "w"
    write_tables(work, *rows, row_group_size=97)
    assert pq.read_table(work / "tables" / "agents.parquet").column("fut_traj").num_chunks > 10
    _build(work)
    t = pq.read_table(work / "prompts" / "prompts.parquet", columns=["key", "text"])
    assert dict(zip(t.column("key").to_pylist(), t.column("text").to_pylist())) == texts


def test_fast_far_agents_fall_back_to_1s_steps_and_fit_the_context():
    s = [sample_row("s1")]
    traj = np.array([-28.7, -14.3]) + np.arange(1, 7)[:, None] * np.array([-9.9, -4.4])
    a = [agent_row("fast", "s1", "construction_vehicle", -28.7, -14.3, 11.2, 2.9, 3.8, -3.1, traj=traj)]
    texts, t = rendered(rows=(s, a, []))
    full = texts["alp/fg/full/fast"]
    assert " moves each 1 s -9.9,-4.4 " not in full  # the 0.5 s step is not listed
    assert " moves each 1 s -19.8,-8.8 -39.6,-17.6 -59.4,-26.4" in full
    assert max(t.column("clip_tokens").to_pylist()) < 77


def test_full_prompts_fit_clip_context_on_the_synthetic_dataset(request, tmp_path):
    from pipeline.tokenizers import load_clip_tokenizer

    root = None
    for name in ("synth_root_noimg", "synth_root"):  # the shared session fixtures (tests/conftest.py)
        try:
            root = request.getfixturevalue(name)
            break
        except pytest.FixtureLookupError:
            pass
    if root is None:  # no shared fixture: a small dataset of our own
        from data.synth import generate

        root = generate(tmp_path / "synth", scenes=2, images=False, progress=False)["dataroot"]
    root, version = root if isinstance(root, tuple) else (root, None)
    man = P.build_prompts(tmp_path / "work", P.PromptConfig(variants=("full",)), dataroot=root, version=version,
                          progress=False, log=lambda *a: None)
    t = pq.read_table(tmp_path / "work" / "prompts" / "prompts.parquet", columns=["kind", "text", "clip_tokens"])
    tok = load_clip_tokenizer()
    _, lengths, _ = tok.encode_batch(t.column("text").to_pylist())
    assert max(lengths) < 77
    assert lengths == t.column("clip_tokens").to_pylist()
    assert {"ego", "fg", "lane"} <= set(t.column("kind").to_pylist())
    assert man["rows"] == t.num_rows


# ----------------------------------------------------------------------------- build / rebuild


def _build(work, log=None, **cfg):
    msgs = []
    man = P.build_prompts(work, P.PromptConfig(**cfg), progress=False, log=msgs.append)
    return man, "\n".join(msgs)


def test_build_writes_the_contract_columns_and_a_manifest_last(tmp_path):
    work = tmp_path / "w"
    write_tables(work, *fixture_rows())
    man, msg = _build(work)
    t = pq.read_table(work / "prompts" / "prompts.parquet")
    for c in ("key", "paradigm", "kind", "token", "sample_token", "city", "split", "variant", "text", "text_hash"):
        assert c in t.column_names
    assert t.num_rows == man["rows"] == 5 * (1 + 3 + 2 + 1)
    stored = json.loads((work / "prompts" / "manifest.json").read_text())
    assert stored["fingerprint"] == man["fingerprint"] and stored["template_version"] == P.TEMPLATE_VERSION
    assert "alp/fg" in msg and "share" in msg  # the distinct-share table is printed


def test_rerun_with_unchanged_inputs_is_a_noop_that_says_so(tmp_path):
    work = tmp_path / "w"
    write_tables(work, *fixture_rows())
    _build(work)
    before = (work / "prompts" / "prompts.parquet").stat().st_mtime_ns
    man, msg = _build(work)
    assert man["noop"] and "nothing to do" in msg
    assert (work / "prompts" / "prompts.parquet").stat().st_mtime_ns == before


def test_changed_tables_variants_or_split_rebuild(tmp_path):
    work = tmp_path / "w"
    s, a, ln = fixture_rows()
    write_tables(work, s, a, ln)
    first, _ = _build(work)
    assert not _build(work, variants=("full",))[0]["noop"]
    assert not _build(work, variants=("full",), split="train")[0]["noop"]
    write_tables(work, s, a[:1], ln, tag="v2")
    man, _ = _build(work, variants=("full",), split="train")
    assert not man["noop"] and man["fingerprint"] != first["fingerprint"]
    assert man["rows"] == 1 + 1 + 2 + 1


def test_an_interrupted_build_leaves_the_previous_prompts_intact(tmp_path, monkeypatch):
    work = tmp_path / "w"
    write_tables(work, *fixture_rows())
    _build(work)
    path = work / "prompts" / "prompts.parquet"
    before = path.read_bytes()
    real = P.pieces_tables

    def dying(p, *args, **kw):  # fail after the first part has been written to the temp file
        for i, item in enumerate(real(p, *args, **kw)):
            if p.kind == "lane":
                raise KeyboardInterrupt
            yield item

    monkeypatch.setattr("pipeline.prompts.render.pieces_tables", dying)  # where render_prompts looks it up
    with pytest.raises(KeyboardInterrupt):
        _build(work, variants=("full",))
    assert path.read_bytes() == before
    assert not [f for f in os.listdir(path.parent) if ".tmp-" in f]
    monkeypatch.setattr("pipeline.prompts.render.pieces_tables", real)
    assert _build(work)[0]["noop"]  # the manifest still describes the intact file


def write_two_sample_tables(work):
    """The fixture sample (Singapore) plus a Boston val sample `s2` with one car."""
    s, a, ln = fixture_rows()
    s.append(sample_row("s2", scene="scene-0002", city="boston", split="val", command="right"))
    a.append(agent_row("car2", "s2", "car", 1.0, 1.0))
    write_tables(work, s, a, ln)


def test_split_filters_samples_and_their_agents(tmp_path):
    work = tmp_path / "w"
    write_two_sample_tables(work)
    _build(work, split="city:boston")
    t = pq.read_table(work / "prompts" / "prompts.parquet")
    assert set(t.column("sample_token").to_pylist()) == {"s2"}
    assert set(t.column("city").to_pylist()) == {"boston"} and set(t.column("split").to_pylist()) == {"val"}


# ----------------------------------------------------------------------------- bad input


def test_unknown_variant_is_a_clear_error():
    with pytest.raises(VLPError, match="unknown prompt variant 'no-speed'"):
        P.parse_variants("full,no-speed")


def test_split_with_no_scenes_and_missing_tables_are_clear_errors(tmp_path):
    with pytest.raises(VLPError, match="build-tables"):
        _build(tmp_path / "empty")
    work = tmp_path / "w"
    write_tables(work, *fixture_rows())
    with pytest.raises(VLPError, match="selects no scene"):
        _build(work, split="train&city:boston")
    with pytest.raises(VLPError, match="unknown split 'nope'"):
        _build(work, split="nope")


def test_bad_table_values_name_the_table_token_and_field(tmp_path):
    s, a, ln = fixture_rows()
    a[0]["x"] = float("nan")
    with pytest.raises(VLPError, match=r"agents.*non-finite x.*car1"):
        rendered(rows=(s, a, ln))
    s, a, ln = fixture_rows()
    s[0]["command"] = "reverse"
    with pytest.raises(VLPError, match=r"samples: command 'reverse' of sample s1"):
        rendered(rows=(s, a, ln))


def test_cli_build_prompts_exit_codes(tmp_path):
    work = tmp_path / "w"
    write_tables(work, *fixture_rows())
    run = lambda *a: subprocess.run([sys.executable, "cli.py", "build-prompts", "--work", str(work), *a],
                                    cwd=ROOT, capture_output=True, text=True)
    r = run("--variants", "full,no-traj")
    assert r.returncode == 0, r.stderr
    assert "alp/fg" in r.stdout and "share" in r.stdout
    r = run("--variants", "full,no-traj")
    assert r.returncode == 0 and "nothing to do" in r.stdout
    r = run("--variants", "nope")
    assert r.returncode == 2 and "unknown prompt variant 'nope'" in r.stderr and "Traceback" not in r.stderr
