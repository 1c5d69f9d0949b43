"""The tree shows its floors (docs/contracts.md, "Module layout"): every project file parsed with `ast`
(scripts/import_graph.py), nothing imported.

Floors, bottom to top: vlp.core < data < pipeline < vlp.model < vlp.train < vlp.eval < vlp.experiments
< vlp.cli < cli. No import (top-level or inside a function) goes from a floor to a higher one, the module
graph has no circle (within a floor neither), an import of our own module sits inside a function only
where it defers a heavy package the importer does not load, and no `_private` name is used outside the
file that defines it (tests, bench and scripts included). The checks are first run on a planted tree,
so a checker that finds nothing cannot pass for a clean one.
"""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _load_tool():
    spec = importlib.util.spec_from_file_location("import_graph", REPO / "scripts" / "import_graph.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["import_graph"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


G = _load_tool()


@pytest.fixture(scope="module")
def graph():
    return G.build(REPO, ("tests", "bench", "scripts"))


def _plant(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))


PLANTED = {
    "cli.py": "import vlp.cli.run\n",
    "vlp/__init__.py": "",
    "vlp/core/__init__.py": "",
    "vlp/core/errors.py": "class VLPError(Exception):\n    pass\n",
    "vlp/core/grid.py": """
        def cells():
            from vlp.model.config import Config  # a core module reaching up, hidden in a function
            return Config
        """,
    "vlp/model/__init__.py": "",
    "vlp/model/config.py": """
        from vlp.core.errors import VLPError
        from vlp.model.model import Model  # config <-> model: a circle within the floor

        class Config:
            def _check(self):
                return VLPError
        """,
    "vlp/model/model.py": """
        import torch

        def build():
            from vlp.model.config import Config
            return Config()._check()  # another file's private member
        class Model:
            pass
        """,
    "vlp/train/__init__.py": "",
    "vlp/train/train.py": """
        import torch

        from vlp.model.model import Model

        def run():
            from vlp.core.errors import VLPError  # light, and the importer loads torch anyway: belongs on top
            from vlp.model import model
            return model._private_helper, VLPError
        """,
    "vlp/cli/__init__.py": "",
    "vlp/cli/run.py": """
        def main():
            from vlp.train.train import run  # defers torch: allowed
            return run()
        """,
    "data/__init__.py": "",
    "data/reader.py": "from vlp.model.config import Config  # data above the model? no: an upward arrow\n",
    "pipeline/__init__.py": "",
}


def test_the_checker_finds_a_planted_circle_upward_arrows_a_needless_deferral_and_private_uses(tmp_path):
    _plant(tmp_path, PLANTED)
    g = G.build(tmp_path)
    assert g.cycles() == [["vlp.model.config", "vlp.model.model"]]
    assert sorted((i.src, i.dst, i.in_function) for i in g.upward()) == [
        ("data.reader", "vlp.model.config", False), ("vlp.core.grid", "vlp.model.config", True)]
    assert sorted((i.src, i.dst) for i in g.unjustified_function_level()) == [
        ("vlp.model.model", "vlp.model.config"),  # config loads torch through model: nothing deferred
        ("vlp.train.train", "vlp.core.errors"), ("vlp.train.train", "vlp.model.model")]
    assert ("vlp.cli.run", "vlp.train.train") in [(i.src, i.dst) for i in g.function_level()]  # justified: torch
    assert sorted((src, owner, name) for src, _, owner, name in g.private_uses) == [
        ("vlp.model.model", "vlp.model.config", "_check"), ("vlp.train.train", "vlp.model.model", "_private_helper")]


def test_every_project_module_is_on_a_floor(graph):
    floors = {m: G.floor_of(m) for m in graph.modules}
    assert floors["vlp.core.losses"] == "vlp.core" and floors["vlp"] == "vlp.core"
    assert floors["data.tables.build"] == "data" and floors["cli"] == "cli"
    assert {"vlp.core", "data", "pipeline", "vlp.model", "vlp.train", "vlp.eval", "vlp.experiments",
            "vlp.cli", "cli"} == set(floors.values())


def test_no_import_circles(graph):
    assert graph.cycles() == []


def test_no_import_points_up_a_floor(graph):
    up = [f"{i.src}:{i.line} -> {i.dst} ({G.floor_of(i.src)} below {G.floor_of(i.dst)})" for i in graph.upward()]
    assert up == []


def test_our_modules_are_imported_at_the_top_unless_the_import_defers_a_heavy_package(graph):
    bad = [f"{i.src}:{i.line} imports {i.dst} inside a function" for i in graph.unjustified_function_level()]
    assert bad == []


def test_no_private_name_is_used_outside_its_file(graph):
    uses = [f"{src}:{line} uses {owner}.{name}" for src, line, owner, name in graph.private_uses]
    assert uses == []


def test_the_command_modules_start_without_heavy_packages():
    """`cli.py --help`, `cli.py COMMAND --help` and `sql` start fast: importing cli.py and every
    command's module loads none of torch, numpy, pyarrow, duckdb, transformers, matplotlib, PIL."""
    code = textwrap.dedent("""
        import importlib, json, sys
        import cli
        for module, _ in cli.COMMANDS.values():
            importlib.import_module(module)
        heavy = ("torch", "numpy", "pyarrow", "duckdb", "transformers", "matplotlib", "PIL", "tensorboard")
        print(json.dumps(sorted(m for m in heavy if m in sys.modules)))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120,
                       env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == []
