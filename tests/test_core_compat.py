"""The core stays installable into a host's old environment (VAD: Python 3.8, torch 1.9-1.13): no
torch-2-only API and no syntax or runtime typing newer than Python 3.8 in vlp/__init__.py and
vlp/core/ (static checks, always run; tests/test_packaging.py runs the core on Python 3.8 + torch
1.9 where `VLP_PY38` names one)."""
import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CORE = [REPO / "vlp" / "__init__.py"] + sorted((REPO / "vlp" / "core").glob("*.py"))

# torch API newer than 1.9 (the version each appeared in): a host pinned to torch 1.9-1.13 lacks it
TORCH_NEWER = {
    "torch.compile": "2.0", "scaled_dot_product_attention": "2.0", "torch.amp": "1.10 (1.9: torch.cuda.amp)",
    "torch.autocast": "1.10", "untyped_storage": "2.0", "torch.func": "2.0", "weights_only": "1.13",
    "torch.export": "2.1", "torch._dynamo": "2.0", "torch.library": "1.13 (custom ops)", "torch.nn.attention": "2.2",
    "torch.utils._pytree": "2.x", "torch.float8": "2.1", "torch.uint16": "2.3", "torch.uint32": "2.3",
    "torch.mps": "1.12", "torch.xpu": "2.4", "device_mesh": "2.2", "torch.distributed.tensor": "2.4",
    "nn.Buffer": "2.5", "set_default_device": "2.0", "get_default_device": "2.3", "torch.nested": "1.13",
    "torch.frombuffer": "1.10", "torch.isin": "1.10", "torch.concatenate": "2.0", ".mT": "1.11",
    "all_gather_into_tensor": "1.13", "reduce_scatter_tensor": "1.13", "approximate=": "1.12 (F.gelu)",
    "register_full_backward_pre_hook": "2.0", "torch.argsort(stable": "1.13", "stable=True": "1.13 (sort / argsort)",
    "torch.cuda.is_bf16_supported": "1.10", "torch.backends.cuda.matmul.allow_tf32": "1.7 ok", "torch.vmap": "2.0",
    "torch.Tensor.to_sparse_csr": "1.10", "torch.set_float32_matmul_precision": "1.12", "torch.testing.assert_close": "1.9 ok",
}
TORCH_NEWER = {k: v for k, v in TORCH_NEWER.items() if not v.endswith(" ok")}
# builtins that cannot be subscripted (list[int]) or united (int | None) at run time on Python 3.8
BUILTIN_TYPES = {"list", "dict", "tuple", "set", "frozenset", "type", "int", "float", "str", "bool", "bytes"}


def code_of(path: Path) -> str:
    """The source without comments and docstrings (they may name the APIs this check refuses)."""
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
                and isinstance(body[0].value.value, str):
            body[0].value.value = ""
    return ast.unparse(tree)


@pytest.mark.parametrize("path", CORE, ids=lambda p: p.name)
def test_the_core_calls_no_torch_api_newer_than_1_9(path):
    code = code_of(path)
    used = {name: since for name, since in TORCH_NEWER.items() if name in code}
    assert not used, f"{path.relative_to(REPO)} uses torch API a torch 1.9-1.13 host lacks: {used}"


@pytest.mark.parametrize("path", CORE, ids=lambda p: p.name)
def test_the_core_parses_as_python_38(path):
    ast.parse(path.read_text(), filename=str(path), feature_version=(3, 8))  # no match, no (with ...), no except*


def runtime_typing_newer_than_38(tree: ast.AST) -> list[str]:
    """`list[int]` / `int | None` outside annotations (evaluated at run time: 3.9 / 3.10 only)."""
    annotations = set()
    for node in ast.walk(tree):
        for a in [getattr(node, "annotation", None), getattr(node, "returns", None)]:
            if a is not None:
                annotations.update(id(n) for n in ast.walk(a))
    bad = []
    for node in ast.walk(tree):
        if id(node) in annotations:
            continue
        if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name) and node.value.id in BUILTIN_TYPES:
            bad.append(f"line {node.lineno}: {ast.unparse(node)}")
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitOr):
            sides = [node.left, node.right]
            if any((isinstance(s, ast.Constant) and s.value is None) or (isinstance(s, ast.Name) and s.id in BUILTIN_TYPES)
                   for s in sides):
                bad.append(f"line {node.lineno}: {ast.unparse(node)}")
    return bad


@pytest.mark.parametrize("path", CORE, ids=lambda p: p.name)
def test_the_core_evaluates_no_typing_newer_than_python_38(path):
    src = path.read_text()
    tree = ast.parse(src)
    assert not runtime_typing_newer_than_38(tree), f"{path.relative_to(REPO)}: {runtime_typing_newer_than_38(tree)}"
    uses_new_annotations = any(re.search(r"\b(list|dict|tuple|set|type)\[|\| None|None \|", ast.unparse(n.annotation))
                               for n in ast.walk(tree) if getattr(n, "annotation", None) is not None)
    if uses_new_annotations:  # fine on 3.8 only when annotations are never evaluated
        assert "from __future__ import annotations" in src, path
    assert "get_type_hints" not in src  # would evaluate them


def test_the_checks_catch_what_they_are_for():
    assert sorted(runtime_typing_newer_than_38(ast.parse("x = isinstance(a, int | None)\nY = dict[str, int]\n"))) == [
        "line 1: int | None", "line 2: dict[str, int]"]
    assert runtime_typing_newer_than_38(ast.parse("def f(a: int | None) -> list[str]: return [a | 1]\n")) == []
    with pytest.raises(SyntaxError):
        ast.parse("match x:\n    case 1: pass\n", feature_version=(3, 8))
    assert "torch.compile" in code_of_text("import torch\nf = torch.compile(g)\n")
    assert "torch.compile" not in code_of_text('"""torch.compile is not used"""\nimport torch\n')


def code_of_text(text: str) -> str:
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(text)
    return code_of(Path(f.name))
