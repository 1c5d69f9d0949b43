"""The project's import graph by floors: `python scripts/import_graph.py [--write docs/import-graph.md]`.

Parses every project file (`vlp/`, `data/`, `pipeline/`, `cli.py`) with `ast` (nothing is imported),
collects each import of a project module (top-level and inside functions; `from pkg import name`
counts as an import of `pkg.name` when that is a module), and prints:

- the floors, bottom to top, and how many modules each holds;
- the arrows between floors, and the arrows that point up (an import from a lower floor to a higher);
- the import circles (strongly connected components of the module graph);
- the imports of project modules made inside functions;
- the `_private` names used outside the file that defines them.

`--write PATH` also writes a Mermaid drawing of the package-level graph (docs/import-graph.md).
tests/test_layout.py runs the same analysis and fails on any circle, upward arrow, function-level
import of a light project module or cross-file private name.
"""
from __future__ import annotations

import argparse
import ast
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("vlp", "data", "pipeline", "cli.py")

# bottom to top; a module belongs to the floor of the longest prefix that names it
FLOORS = ("vlp.core", "data", "pipeline", "vlp.model", "vlp.train", "vlp.eval", "vlp.experiments", "vlp.cli", "cli")
FLOOR_OF_PREFIX = {"vlp": "vlp.core"}  # vlp/__init__.py: the core's lazy public names

# Third-party packages that are heavy to import; a function-level import of our own module is
# allowed only when that module pulls one of these in at its top level (directly or through our
# modules), and the importer itself does not (otherwise the deferral buys nothing).
HEAVY = ("torch", "torchvision", "transformers", "duckdb", "matplotlib", "tensorboard", "PIL", "pyarrow", "numpy",
         "safetensors", "shapely", "tokenizers", "scipy")


@dataclass
class Import:
    src: str  # importing module
    dst: str  # imported project module
    line: int
    in_function: bool


@dataclass
class Graph:
    modules: dict[str, Path]
    imports: list[Import]
    heavy_top: dict[str, set[str]]  # module -> heavy packages it imports at top level itself
    private_uses: list[tuple[str, int, str, str]] = field(default_factory=list)  # (src, line, owner, name)

    # -- derived -----------------------------------------------------------------------------
    def edges(self) -> set[tuple[str, str]]:
        return {(i.src, i.dst) for i in self.imports if i.src != i.dst}

    def upward(self) -> list[Import]:
        return [i for i in self.imports if FLOORS.index(floor_of(i.src)) < FLOORS.index(floor_of(i.dst))]

    def cycles(self) -> list[list[str]]:
        return strongly_connected(self.modules, self.edges())

    def function_level(self) -> list[Import]:
        return [i for i in self.imports if i.in_function]

    def pulls_heavy(self) -> dict[str, set[str]]:
        """module -> heavy packages it loads when imported (its own top-level ones and its top-level
        project imports', transitively)."""
        top = defaultdict(set)
        for i in self.imports:
            if not i.in_function:
                top[i.src].add(i.dst)
        memo: dict[str, set[str]] = {}

        def visit(m: str, stack: frozenset) -> set[str]:
            if m in memo:
                return memo[m]
            out = set(self.heavy_top.get(m, ()))
            for d in top.get(m, ()):
                if d not in stack:
                    out |= visit(d, stack | {d})
            memo[m] = out
            return out

        return {m: visit(m, frozenset({m})) for m in self.modules}

    def unjustified_function_level(self) -> list[Import]:
        """Function-level imports of our own modules that defer nothing heavy."""
        heavy = self.pulls_heavy()
        return [i for i in self.function_level() if not heavy[i.dst] or heavy[i.src] >= heavy[i.dst]]

    def floor_arrows(self) -> Counter:
        return Counter((floor_of(a), floor_of(b)) for a, b in self.edges() if floor_of(a) != floor_of(b))


def floor_of(module: str) -> str:
    best = max((f for f in FLOORS if module == f or module.startswith(f + ".")), key=len, default=None)
    if best is None:
        best = FLOOR_OF_PREFIX.get(module)
    if best is None:
        raise ValueError(f"{module}: on no floor (FLOORS in scripts/import_graph.py)")
    return best


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_files(root: Path = ROOT) -> dict[str, Path]:
    files = {}
    for src in SOURCES:
        p = root / src
        for f in ([p] if p.is_file() else sorted(p.rglob("*.py"))):
            if "__pycache__" not in f.parts:
                files[module_name(f, root)] = f
    return files


def _resolve(name: str, modules: dict) -> str | None:
    """The project module `name` or its nearest enclosing project module/package."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def _top_package(node) -> str:
    return node.split(".")[0]


class _Visitor(ast.NodeVisitor):
    def __init__(self, module: str, modules: dict):
        self.module, self.modules = module, modules
        self.depth = 0  # function nesting
        self.imports: list[Import] = []
        self.heavy: set[str] = set()
        self.from_names: list[tuple[int, str, str]] = []  # (line, module, name) for `from module import name`
        self.aliases: dict[str, str] = {}  # local name -> project module (import x.y as z / from x import mod)
        self.attr_uses: list[tuple[int, str, str]] = []  # (line, module, attr)

    def visit_FunctionDef(self, node):
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_AsyncFunctionDef = visit_FunctionDef
    visit_Lambda = visit_FunctionDef

    def _add(self, target: str | None, line: int):
        if target is not None and target != self.module:
            imp = Import(self.module, target, line, self.depth > 0)
            if imp not in self.imports:  # `from m import a, b`: one import of m
                self.imports.append(imp)

    def visit_Import(self, node):
        for a in node.names:
            if _top_package(a.name) in HEAVY and self.depth == 0:
                self.heavy.add(_top_package(a.name))
            target = _resolve(a.name, self.modules)
            self._add(target, node.lineno)
            if target is not None:
                self.aliases[a.asname or a.name.split(".")[0]] = target if a.asname else a.name.split(".")[0]

    def visit_ImportFrom(self, node):
        if node.level:  # relative imports: none in this project; resolve against the package
            base = self.module.split(".")
            base = base[: len(base) - node.level + (1 if self.modules[self.module].name == "__init__.py" else 0)]
            mod = ".".join(base + ([node.module] if node.module else []))
        else:
            mod = node.module or ""
        if _top_package(mod) in HEAVY and self.depth == 0:
            self.heavy.add(_top_package(mod))
        for a in node.names:
            full = f"{mod}.{a.name}"
            if full in self.modules:  # from pkg import module
                self._add(full, node.lineno)
                self.aliases[a.asname or a.name] = full
            else:
                self._add(_resolve(mod, self.modules), node.lineno)
                if mod in self.modules:
                    self.from_names.append((node.lineno, mod, a.name))

    def visit_Constant(self, node):
        # "pkg.module._name": a monkeypatch target names a private of another module
        if isinstance(node.value, str) and "._" in node.value and " " not in node.value:
            mod, _, name = node.value.rpartition(".")
            if mod in self.modules:
                self.attr_uses.append((node.lineno, mod, name))

    def visit_Call(self, node):
        # monkeypatch.setattr(module, "_name", ...) / getattr(module, "_name")
        if len(node.args) >= 2 and isinstance(node.args[0], ast.Name) and node.args[0].id in self.aliases \
                and isinstance(node.args[1], ast.Constant) and isinstance(node.args[1].value, str):
            self.attr_uses.append((node.lineno, self.aliases[node.args[0].id], node.args[1].value))
        self.generic_visit(node)

    def visit_Attribute(self, node):
        chain, n = [node.attr], node.value
        while isinstance(n, ast.Attribute):
            chain.append(n.attr)
            n = n.value
        if isinstance(n, ast.Name) and n.id in self.aliases:
            dotted = [self.aliases[n.id]] + chain[::-1]
            # the longest prefix that is a module; the next part is the attribute used
            for k in range(len(dotted) - 1, 0, -1):
                mod = ".".join(dotted[:k])
                if mod in self.modules:
                    self.attr_uses.append((node.lineno, mod, dotted[k]))
                    break
        self.generic_visit(node)


def _defined_names(tree: ast.Module) -> set[str]:
    """Names a module defines at top level (functions, classes, assignments, imports)."""
    out = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            for t in (node.targets if isinstance(node, ast.Assign) else [node.target]):
                for n in ast.walk(t):
                    if isinstance(n, ast.Name):
                        out.add(n.id)
    return out


def build(root: Path = ROOT, extra_users: tuple[str, ...] = ()) -> Graph:
    """The graph of the project's modules. `extra_users`: folders (tests, bench, scripts) whose private
    name uses are checked too (they are on no floor and may import anything)."""
    modules = project_files(root)
    trees = {m: ast.parse(p.read_text(), filename=str(p)) for m, p in modules.items()}
    imports, heavy, privates = [], {}, []
    defined = {m: _defined_names(t) for m, t in trees.items()}
    users = dict(trees)
    for folder in extra_users:
        for f in sorted((root / folder).rglob("*.py")):
            users[f"{folder}/{f.relative_to(root / folder)}"] = ast.parse(f.read_text(), filename=str(f))
    for m, tree in users.items():
        v = _Visitor(m, modules | ({m: Path(m)} if m not in modules else {}))
        v.visit(tree)
        if m in modules:
            imports += v.imports
            heavy[m] = v.heavy
        for line, owner, name in v.from_names + v.attr_uses:
            if _is_private(name) and owner != m:
                privates.append((m, line, owner, name))
    # private members of our classes (`obj._name`) used in a file that does not define them
    members = {m: _private_members(t) for m, t in users.items()}
    for m, tree in users.items():
        mine = members[m] | {n for n in _defined_names(tree) if _is_private(n)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _is_private(node.attr) and node.attr not in mine \
                    and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                owner = next((o for o in sorted(modules) if o != m and node.attr in members[o]), None)
                if owner is not None:
                    privates.append((m, node.lineno, owner, node.attr))
    return Graph(modules, imports, heavy, sorted(set(privates)))


def _is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _private_members(tree: ast.Module) -> set[str]:
    """`_names` a file's classes define: methods, class attributes and `self._name = ...`."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            for b in node.body:
                if isinstance(b, (ast.FunctionDef, ast.AsyncFunctionDef)) and _is_private(b.name):
                    out.add(b.name)
                elif isinstance(b, (ast.Assign, ast.AnnAssign)):
                    for tgt in (b.targets if isinstance(b, ast.Assign) else [b.target]):
                        if isinstance(tgt, ast.Name) and _is_private(tgt.id):
                            out.add(tgt.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store) and _is_private(node.attr) \
                and isinstance(node.value, ast.Name) and node.value.id == "self":
            out.add(node.attr)
    return out


def strongly_connected(nodes, edges) -> list[list[str]]:
    """Tarjan's SCCs of size > 1 (no self-loops here: a module's import of itself is skipped)."""
    adj = defaultdict(list)
    for a, b in edges:
        adj[a].append(b)
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    sys.setrecursionlimit(max(10000, sys.getrecursionlimit()))

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in adj[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return sorted(out)


def mermaid(g: Graph) -> str:
    arrows = g.floor_arrows()
    ids = {f: f.replace(".", "_") for f in FLOORS}
    count = Counter(floor_of(m) for m in g.modules)
    lines = ["```mermaid", "flowchart BT"]
    for f in FLOORS:
        lines.append(f'    {ids[f]}["{f} ({count[f]} modules)"]')
    for (a, b), n in sorted(arrows.items(), key=lambda kv: (FLOORS.index(kv[0][0]), FLOORS.index(kv[0][1]))):
        up = FLOORS.index(a) < FLOORS.index(b)
        lines.append(f"    {ids[a]} {'-. UP .->' if up else '-->'}|{n}| {ids[b]}")
    lines.append("```")
    return "\n".join(lines)


def report(g: Graph) -> str:
    count = Counter(floor_of(m) for m in g.modules)
    out = ["floors (bottom to top):"]
    out += [f"  {i}  {f:<16} {count[f]:>3} modules" for i, f in enumerate(FLOORS)]
    arrows = g.floor_arrows()
    up = g.upward()
    out.append(f"module imports: {len(g.edges())} arrows between modules, {sum(arrows.values())} between floors, "
               f"{len({(i.src, i.dst) for i in up})} pointing up")
    for i in up:
        out.append(f"  up: {i.src} -> {i.dst} (line {i.line}{', in a function' if i.in_function else ''})")
    cycles = g.cycles()
    out.append(f"import circles: {len(cycles)}")
    out += [f"  circle: {' <-> '.join(c)}" for c in cycles]
    fl = g.function_level()
    bad = g.unjustified_function_level()
    out.append(f"imports of project modules inside functions: {len(fl)} ({len(bad)} defer nothing heavy)")
    out += [f"  in function: {i.src}:{i.line} -> {i.dst}" for i in bad]
    out.append(f"private names used outside their file: {len({(o, n) for _, _, o, n in g.private_uses})} names, "
               f"{len(g.private_uses)} uses")
    out += [f"  private: {src}:{line} uses {owner}.{name}" for src, line, owner, name in g.private_uses]
    return "\n".join(out)


def write_drawing(g: Graph, path: Path) -> None:
    arrows = g.floor_arrows()
    text = (
        "# Import graph (package level)\n\n"
        "Written by `python scripts/import_graph.py --write docs/import-graph.md` from the source (`ast`, "
        "nothing imported); `tests/test_layout.py` fails on any arrow pointing up, any import circle, any "
        "function-level import of a light project module and any `_private` name used outside its file.\n"
        "Floors bottom to top; an arrow `A --> B` with its count: modules of A import modules of B.\n\n"
        + mermaid(g) + "\n\n"
        f"{len(g.modules)} modules, {len(g.edges())} module-to-module arrows, {sum(arrows.values())} between floors, "
        f"{len(g.upward())} pointing up, {len(g.cycles())} circles. `cli.py` reaches the command modules "
        "(`vlp.cli.*`, `data.*_cli`, `pipeline.*_cli`) through its `COMMANDS` table and `vlp/__init__.py` the "
        "core's public names through `_EXPORTS`, both by `importlib` (down, and not drawn).\n\n"
        "## Modules by floor (bottom to top)\n\n"
        + "".join(f"- `{f}`: " + ", ".join(f"`{m}`" for m in sorted(g.modules) if floor_of(m) == f) + "\n"
                  for f in FLOORS)
    )
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", metavar="PATH", help="also write the Mermaid drawing there (docs/import-graph.md)")
    ap.add_argument("--users", default="tests,bench,scripts",
                    help="folders whose private-name uses are checked too (comma-separated; '' for none)")
    a = ap.parse_args(argv)
    g = build(ROOT, tuple(x for x in a.users.split(",") if x))
    print(report(g))
    if a.write:
        write_drawing(g, ROOT / a.write if not Path(a.write).is_absolute() else Path(a.write))
        print(f"wrote {a.write}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
