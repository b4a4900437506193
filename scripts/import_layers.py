"""The package's internal import graph, by layer: every upward import and every cycle, or none.

    .venv/bin/python scripts/import_layers.py [--quiet]

The layers are written out below (`LAYERS`, lowest first). A module may import from its own layer and the layers
under it, never from one above; and no two modules (nor two packages: `scvla.eval`, `scvla.train`, ...) may reach
each other through their imports. Every import counts: module-level ones and those inside a function (which often
only hide a loop) or under `if TYPE_CHECKING:`. Prints each layer's modules with what they import (`f:` marks an
import inside a function), then the upward imports and the cycles; exits 1 if there is any, or if a module sits
in no layer. tests/test_layers.py runs it, so the house stays clean.
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "scvla"
SRC = Path(__file__).resolve().parents[1] / "src" / PACKAGE

# Lowest first. A name is a module or a package (its modules with it); the longest name that fits a module wins.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("foundation", ("scvla", "scvla.errors", "scvla.io", "scvla.checks", "scvla.seeds", "scvla.provenance",
                    "scvla.runtime", "scvla.profiles", "scvla.checkpoint")),
    ("parts", ("scvla.data", "scvla.envs", "scvla.models", "scvla.rl")),
    ("run folder", ("scvla.runfolder",)),
    ("policies", ("scvla.policies",)),
    ("policy servers and baselines", ("scvla.serve", "scvla.baselines")),
    ("stages", ("scvla.eval", "scvla.train")),
    ("jobs", ("scvla.pipeline", "scvla.bench")),
    ("command line", ("scvla.cli",)),
]


@dataclass(frozen=True)
class Import:
    source: str
    target: str
    line: int
    in_function: bool


def module_names(src: Path, package: str = PACKAGE) -> dict[str, Path]:
    """Every module of the package under `src`: dotted name -> file (a package is its __init__.py)."""
    out = {}
    for path in sorted(src.rglob("*.py")):
        parts = [package, *path.relative_to(src).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _inside_function(tree: ast.AST) -> set[int]:
    """ids of the import nodes that sit inside a function body."""
    inner = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            inner.update(id(n) for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom)))
    return inner


def imports(src: Path, package: str = PACKAGE) -> list[Import]:
    """Every import of one of the package's modules by another (itself excluded), module-level or not."""
    modules = module_names(src, package)
    out = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        inner = _inside_function(tree)
        is_package = path.name == "__init__.py"
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: from the module's package, `level` steps up
                    base = name.split(".")[: len(name.split(".")) - node.level + is_package]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                # `from a import b`: the module a.b if there is one, else a
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
            for t in dict.fromkeys(targets):
                while t and t not in modules and "." in t:  # `import scvla.a.b.Name`-like: the module it names
                    t = t.rsplit(".", 1)[0]
                if t in modules and t != name:
                    out.append(Import(name, t, node.lineno, id(node) in inner))
    return out


def layer_of(module: str, layers=LAYERS) -> int | None:
    best, index = -1, None
    for i, (_, names) in enumerate(layers):
        for n in names:
            fits = module == n or (n != PACKAGE and module.startswith(n + "."))
            if fits and len(n) > best:
                best, index = len(n), i
    return index


def package_of(module: str) -> str:
    """scvla.eval.rollout -> scvla.eval; scvla.errors -> scvla.errors; scvla -> scvla."""
    return ".".join(module.split(".")[:2])


def cycles(edges: set[tuple[str, str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted; sorted."""
    graph: dict[str, list[str]] = {}
    for a, b in sorted(edges):
        graph.setdefault(a, []).append(b)
        graph.setdefault(b, [])
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return sorted(found)


@dataclass
class Check:
    imports: list[Import]
    unlayered: list[str]
    upward: list[Import]
    module_cycles: list[list[str]]
    package_cycles: list[list[str]]

    @property
    def clean(self) -> bool:
        return not (self.unlayered or self.upward or self.module_cycles or self.package_cycles)


def check(found: list[Import], modules, layers=LAYERS) -> Check:
    unlayered = sorted(m for m in modules if layer_of(m, layers) is None)
    upward = [i for i in found if None not in (layer_of(i.source, layers), layer_of(i.target, layers))
              and layer_of(i.target, layers) > layer_of(i.source, layers)]
    packages = {(package_of(i.source), package_of(i.target)) for i in found}
    return Check(found, unlayered, upward, cycles({(i.source, i.target) for i in found}),
                 cycles({(a, b) for a, b in packages if a != b}))


def _short(module: str) -> str:
    return module.removeprefix(PACKAGE + ".") if module != PACKAGE else PACKAGE


def report(res: Check, modules, layers=LAYERS, quiet: bool = False) -> str:
    lines = []
    if not quiet:
        by_source: dict[str, list[Import]] = {}
        for i in res.imports:
            by_source.setdefault(i.source, []).append(i)
        for n, (title, _) in enumerate(layers):
            lines.append(f"layer {n}: {title}")
            for m in sorted(x for x in modules if layer_of(x, layers) == n):
                deps = sorted({(i.in_function, _short(i.target)) for i in by_source.get(m, [])})
                top = [t for f, t in deps if not f]
                inner = [t for f, t in deps if f and t not in top]
                text = ", ".join(top) + (("; " if top else "") + "f: " + ", ".join(inner) if inner else "")
                lines.append(f"  {_short(m)}" + (f" -> {text}" if text else ""))
        lines.append("")
    n_inner = sum(i.in_function for i in res.imports)
    lines.append(f"{len(modules)} modules, {len(res.imports)} internal imports "
                 f"({len(res.imports) - n_inner} module-level, {n_inner} inside functions)")
    for m in res.unlayered:
        lines.append(f"IN NO LAYER: {m} (add it to LAYERS in scripts/import_layers.py)")
    lines.append(f"upward imports: {len(res.upward)}")
    for i in res.upward:
        src, dst = layers[layer_of(i.source, layers)][0], layers[layer_of(i.target, layers)][0]
        lines.append(f"  {_short(i.source)}:{i.line} -> {_short(i.target)}"
                     f"{' (inside a function)' if i.in_function else ''}  [{src} -> {dst}]")
    lines.append(f"module cycles: {len(res.module_cycles)}")
    lines += [f"  {' <-> '.join(map(_short, c))}" for c in res.module_cycles]
    lines.append(f"package cycles: {len(res.package_cycles)}")
    lines += [f"  {' <-> '.join(map(_short, c))}" for c in res.package_cycles]
    return "\n".join(lines)


def main(args: list[str]) -> int:
    modules = module_names(SRC)
    res = check(imports(SRC), modules)
    print(report(res, modules, quiet="--quiet" in args))
    return 0 if res.clean else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
