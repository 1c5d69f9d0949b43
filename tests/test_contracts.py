"""One home per contract (vlp/core/contracts.py, vlp/core/manifest.py): the values, and a grep of the tree
so that a second literal copy of a key format, the variants, the prompt kinds, the ego box or a
manifest reader cannot come back."""
from __future__ import annotations

import io
import json
import re
import tokenize
from pathlib import Path

import numpy as np
import pytest

from vlp.core import contracts as K
from vlp.core.errors import VLPError

ROOT = Path(__file__).resolve().parent.parent
CODE_DIRS = ("vlp", "pipeline", "data", "bench")


def _sources(include_tests: bool = False):
    files = [ROOT / "cli.py"] + [p for d in CODE_DIRS for p in sorted((ROOT / d).rglob("*.py"))]
    if include_tests:
        files += sorted((ROOT / "tests").glob("*.py"))
    return [p for p in files if p.is_file()]


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


def _code_tokens(path: Path):
    """(line, token string) of the NUMBER and STRING tokens of a file (comments and docstrings excluded
    from NUMBER hits by construction; STRING tokens are kept for the key patterns)."""
    out = []
    for tok in tokenize.generate_tokens(io.StringIO(path.read_text(encoding="utf-8")).readline):
        if tok.type in (tokenize.NUMBER, tokenize.STRING) or tok.type == getattr(tokenize, "FSTRING_START", -1):
            out.append((tok.start[0], tok.type, tok.string))
    return out


# ------------------------------------------------------------------ values

def test_prompt_keys_round_trip_and_lane_tokens_keep_their_slash():
    assert K.prompt_key("alp", "fg", "full", "ann-1") == "alp/fg/full/ann-1"
    key = K.prompt_key("alp", "lane", "no-traj", "s1/boundary-3#1")
    assert K.parse_prompt_key(key) == ("alp", "lane", "no-traj", "s1/boundary-3#1")
    with pytest.raises(VLPError, match="not a prompt key: 'slp/fg/full/x'"):
        K.parse_prompt_key("slp/fg/full/x")


def test_the_prompt_builder_uses_the_contracts_lists():
    from pipeline import prompts as P

    assert P.VARIANTS is K.VARIANTS and P.KINDS is K.PROMPT_KINDS
    assert tuple(P.DROPS) == K.VARIANTS and tuple(P.GROUPS) == K.PROMPT_KINDS
    assert P.PromptConfig().ego_size == (K.EGO_LENGTH_M, K.EGO_WIDTH_M, K.EGO_HEIGHT_M)


def test_every_ego_footprint_default_is_the_contracts_box():
    from vlp.eval.metrics import CollisionConfig
    from vlp.eval.plots import EGO_BOX
    from vlp.core.raster import ego_box
    from vlp.eval.vad_metric import VADConfig

    c, v = CollisionConfig(), VADConfig()
    assert (c.ego_length, c.ego_width, c.ego_front_offset) == (K.EGO_LENGTH_M, K.EGO_WIDTH_M, K.EGO_CENTRE_X_M)
    assert (v.ego_length, v.ego_width, v.ego_front, v.lidar_x) == (K.EGO_LENGTH_M, K.EGO_WIDTH_M,
                                                                    K.EGO_AHEAD_OF_LIDAR_M, K.LIDAR_X_M)
    assert tuple(ego_box()[0]) == EGO_BOX == (K.EGO_CENTRE_X_M, 0.0, K.EGO_LENGTH_M, K.EGO_WIDTH_M, 0.0)
    # the centre 1.44 m ahead of the ego pose is VAD's 0.5 m ahead of the lidar, the lidar 0.94 m ahead
    assert abs(K.EGO_AHEAD_OF_LIDAR_M + K.LIDAR_X_M - K.EGO_CENTRE_X_M) < 0.005


def test_the_default_ranges_of_tables_and_model_grid_are_the_contracts_range():
    from data.tables import TablesConfig
    from vlp.model.config import ModelConfig
    from vlp.core.grid import BEVGrid

    for x, y in ((TablesConfig().x_range, TablesConfig().y_range), (BEVGrid().x_range, BEVGrid().y_range),
                 (ModelConfig().x_range, ModelConfig().y_range)):
        assert tuple(x) == K.AGENT_X_RANGE_M and tuple(y) == K.AGENT_Y_RANGE_M


def test_in_range_is_the_centre_inside_the_range_edges_included_with_at_least_one_point():
    x = np.array([30.0, 30.01, -30.0, 0.0, 0.0, 5.0])
    y = np.array([15.0, 0.0, -15.0, -15.01, 0.0, 0.0])
    pts = np.array([1, 1, 1, 1, 0, 3])
    np.testing.assert_array_equal(K.in_range(x, y, pts), [True, False, True, False, False, True])
    np.testing.assert_array_equal(K.in_range(x, y, pts, (-5.0, 5.0), (-1.0, 1.0)), [False] * 5 + [True])


def test_gets_prompt_wants_a_detection_label_and_in_range_nulls_count_as_neither():
    label = np.array(["car", "", "pedestrian", "barrier"])
    np.testing.assert_array_equal(K.gets_prompt(label, [True, True, False, True]), [True, False, False, True])
    obj = np.array(["car", None, "bus", ""], dtype=object)
    np.testing.assert_array_equal(K.gets_prompt(obj, np.array([True, True, None, True], dtype=object)),
                                  [True, False, False, False])


def test_a_grid_inside_the_tables_range_passes_and_one_beyond_names_both_ranges_and_the_fix():
    K.check_grid_within_tables((-30, 30), (-15, 15), (-30, 30), (-15, 15), "m.json")
    K.check_grid_within_tables((-20, 10), (-5, 5), (-30, 30), (-15, 15), "m.json")
    with pytest.raises(VLPError) as e:
        K.check_grid_within_tables((-30, 30), (-20, 15), (-30, 30), (-15, 15), "WORK/tables/manifest.json")
    msg = str(e.value)
    assert "\n" not in msg and "y_range [-20.0, 15.0]" in msg and "y_range [-15.0, 15.0]" in msg
    assert "WORK/tables/manifest.json" in msg and "build-prompts" in msg and "--y-range=-20,15" in msg


def test_parse_range():
    assert K.parse_range("-40,40", "--x-range") == (-40.0, 40.0)
    for bad in ("40,-40", "1", "a,b", "1,2,3"):
        with pytest.raises(VLPError, match="--x-range"):
            K.parse_range(bad, "--x-range")


# ------------------------------------------------------------------ manifests

def test_a_manifest_is_written_atomically_with_its_kind_and_read_back(tmp_path):
    from vlp.core.manifest import read_manifest, write_manifest

    p = tmp_path / "m" / "manifest.json"
    out = write_manifest(p, {"rows": 3, "format": 2, "kind": "stale"}, "tables")
    assert list(out)[:2] == ["format", "kind"] and out["kind"] == "tables"
    assert json.loads(p.read_text()) == {"format": 2, "kind": "tables", "rows": 3}
    assert [f.name for f in p.parent.iterdir()] == ["manifest.json"]  # no temp file left
    assert read_manifest(p, "tables", 2, "rebuild") == out
    assert read_manifest(tmp_path / "none.json", "tables", 2, "rebuild", required=False) is None


@pytest.mark.parametrize("text, kind, fmt, problem", [
    (None, "tables", 2, r"missing; run `x`"),
    ("{oops", "tables", 2, r"not valid JSON .*; run `x`"),
    ("[1, 2]", "tables", 2, r"not a manifest \(a JSON list"),
    ('{"format": 2, "kind": "embeddings"}', "tables", 2, r"a 'embeddings' manifest where a 'tables' manifest belongs; run `x`"),
    ('{"format": 1}', "embeddings", (2, 3), r"manifest format 1, this version reads format 2 or 3; run `x`"),
])
def test_a_bad_manifest_is_one_line_naming_the_file_and_the_rebuild(tmp_path, text, kind, fmt, problem):
    from vlp.core.manifest import read_manifest

    p = tmp_path / "manifest.json"
    if text is not None:
        p.write_text(text)
    with pytest.raises(VLPError, match=re.escape(str(p)) + ": " + problem) as e:
        read_manifest(p, kind, fmt, "run `x`")
    assert "\n" not in str(e.value)


def test_a_manifest_from_before_kinds_reads_as_the_kind_asked_for(tmp_path):
    from vlp.core.manifest import read_manifest

    p = tmp_path / "manifest.json"
    p.write_text('{"format": 1, "lm": "minilm"}')
    assert read_manifest(p, "embeddings", 1, "rerun")["lm"] == "minilm"


def test_the_embedding_cache_writer_and_the_bank_share_one_format_constant():
    from pipeline import cache
    from vlp.core import bank, manifest

    assert cache.FORMAT == bank.MANIFEST_FORMAT == manifest.EMBEDDINGS_FORMAT


# ------------------------------------------------------------------ no second copies

KEY_PATTERN = re.compile(r"""^f['"](alp|slp)/(\{|(ego|fg|lane)/\{)|^f['"]\{\w+\}/\{\w+\}/\{\w+\}/""")


def second_copies(files) -> list[str]:
    """(rel, path) pairs -> the literal copies found: a prompt key f-string with a variable kind or
    variant, a VARIANTS / prompt-kinds tuple, the ego box numbers (code, not prose), a manifest
    parsed with json.loads instead of vlp.core.manifest.read_manifest, the agent predicate written out."""
    hits = []
    for rel, p in files:
        text = p.read_text(encoding="utf-8")
        test = rel.startswith("tests/")
        if re.search(r"^\s*_?VARIANTS\s*=\s*\(", text, re.M):
            hits.append(f"{rel}: VARIANTS = (...)")
        if re.search(r"""\(\s*\(\s*['"]alp['"]\s*,\s*['"]ego['"]\s*\)\s*,""", text):
            hits.append(f"{rel}: a prompt-kinds tuple")
        if re.search(r"""\(\s*['"]right['"]\s*,\s*['"]left['"]\s*,\s*['"]straight['"]\s*\)""", text) and not test:
            hits.append(f"{rel}: a driving-commands tuple (use vlp.core.contracts.COMMANDS)")
        for line_no, typ, tok in _code_tokens(p):
            if typ == tokenize.NUMBER and tok in ("4.084", "1.44", "0.943713") and not test:
                hits.append(f"{rel}:{line_no}: ego box / footprint centre / lidar offset {tok}")
        for i, line in enumerate(text.splitlines(), 1):
            for m in re.finditer(r"""f['"][^'"]*['"]""", line):
                if KEY_PATTERN.search(m.group(0)):
                    hits.append(f"{rel}:{i}: prompt key f-string {m.group(0)}")
            if not test and rel != "vlp/core/manifest.py" and re.search(r"json\.loads?\(.*manifest", line, re.I):
                hits.append(f"{rel}:{i}: a manifest read without vlp.core.manifest.read_manifest")
            if not test and re.search(r"in_range\b.*&.*label|label.*&.*in_range\b", line) and "gets_prompt" not in line:
                hits.append(f"{rel}:{i}: the agent predicate (in_range & label) written out, not gets_prompt")
    return hits


def test_no_second_literal_copy_of_a_contract_in_the_tree():
    skip = {"vlp/core/contracts.py", "tests/test_contracts.py",
            "data/synth.py"}  # the synthetic rig's LIDAR_TOP calibration (0.943713) is world data
    files = [(_rel(p), p) for p in _sources(include_tests=True) if _rel(p) not in skip]
    hits = second_copies(files)
    assert hits == [], "\n".join(hits)


def test_the_grep_catches_planted_copies(tmp_path):
    """The check above can fail: each kind of copy, planted in a module, is reported."""
    planted = tmp_path / "copy.py"
    planted.write_text('VARIANTS = ("full",)\nKINDS = (("alp", "ego"), ("slp", "ego"))\n'
                       'KEY = lambda v, t: f"alp/fg/{v}/{t}"\nK2 = lambda p, k, v: f"{p}/{k}/{v}/"\n'
                       'L = 4.084  # a comment saying 1.44 is not a hit\n'
                       'import json\nm = json.loads(open("manifest.json").read())\n'
                       'keep = a["in_range"] & (a["label"] != "")\n'
                       'CMDS = ("right", "left", "straight")\n')
    hits = "\n".join(second_copies([("vlp/copy.py", planted)]))
    for what in ("VARIANTS", "prompt-kinds tuple", 'f"alp/fg/{v}/{t}"', 'f"{p}/{k}/{v}/"', "4.084", "manifest read",
                 "agent predicate", "driving-commands tuple"):
        assert what in hits, what
    assert "1.44" not in hits
    assert second_copies([("tests/copy.py", planted)]) != []  # tests may not copy VARIANTS or keys either
