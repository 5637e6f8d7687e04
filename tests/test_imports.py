"""Layering of the library: nerfcbf_drake imports no entry point (diagrams/, tests/, bench/),
and its modules form no import cycle, counting imports inside functions too.

Self-contained (reads the sources with `ast`, imports nothing), so it runs in a clean clone.
"""

import ast
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ENTRY_POINTS = ("diagrams", "tests", "bench")


def import_graph(root, package="nerfcbf_drake"):
    """(edges: module -> set of package modules it imports, entry-point imports as text).

    Every `import` and `from ... import` anywhere in a module counts (module level, inside
    functions, under `if`). `from pkg import name` depends on the submodule `pkg.name` when
    there is one, else on `pkg` itself.
    """
    root = Path(root)
    modules = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        modules[name] = path
    edges = {name: set() for name in modules}
    entry_point_imports = []
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # Relative: resolve against this module's package.
                    base = name.split(".") if is_package else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                subs = [f"{source}.{alias.name}" for alias in node.names]
                targets = [t for t in subs if t in modules]
                if len(targets) < len(subs):
                    targets.append(source)
            else:
                continue
            for target in targets:
                if target.split(".")[0] in ENTRY_POINTS:
                    entry_point_imports.append(f"{name} imports {target}")
                # Importing a module's own submodule from its package (nerf/__init__ ->
                # nerf.x) is an ordinary edge; it is a cycle only if x imports back.
                if target in modules and target != name:
                    edges[name].add(target)
    return edges, entry_point_imports


def import_cycles(edges):
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, cycles = {}, {}, set(), [], []
    for start in edges:
        if start in index:
            continue
        work = [(start, iter(sorted(edges[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(edges[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    cycles.append(sorted(component))
    return cycles


def test_library_imports_no_entry_point():
    _, entry_point_imports = import_graph(REPO)
    assert entry_point_imports == []


def test_library_has_no_import_cycle():
    edges, _ = import_graph(REPO)
    assert len(edges) > 20  # The whole package was read, subpackages included.
    assert "nerfcbf_drake.nerf.build" in edges["nerfcbf_drake.nerf"]  # Lazy imports count.
    assert import_cycles(edges) == []


def _write_package(root, files):
    for rel, text in files.items():
        path = root / "pkg" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))


def test_the_check_finds_function_level_cycles_and_entry_points(tmp_path):
    _write_package(
        tmp_path,
        {
            "__init__.py": "",
            "a.py": "from pkg import b\n",
            "b.py": "def f():\n    from pkg.sub import c\n",
            "sub/__init__.py": "from .c import thing\n",
            "sub/c.py": "def g():\n    from ..a import x\n    import diagrams.cli\n",
            "d.py": "import pkg.a\n",  # Depends on the cycle but is not part of it.
        },
    )
    edges, entry_point_imports = import_graph(tmp_path, package="pkg")
    assert edges["pkg.sub"] == {"pkg.sub.c"}
    assert edges["pkg.sub.c"] == {"pkg.a"}
    assert import_cycles(edges) == [["pkg.a", "pkg.b", "pkg.sub.c"]]
    assert entry_point_imports == ["pkg.sub.c imports diagrams.cli"]


# The library's floors, bottom up (README "Layout"): a module imports only from its own floor
# or the floors below. The data path reads top to bottom: sensing -> map/SLAM -> barrier ->
# search -> command -> plant, with evaluation only watching; config, the registry of named
# choices and the simulation compose everything, campaigns and the paper's experiments run
# on top.
LAYERS = (
    ("errors", "options", "outputs", "timing", "assets", "cache", "thread_budget"),
    ("robots",),
    ("scenes",),
    ("sensing",),
    ("safety",),
    ("nerf",),
    ("slam",),
    ("evaluation",),
    ("baselines",),
    ("config", "registry", "sim"),
    ("ros2",),
    ("campaign",),
    ("experiments",),
)


def _unit(module):
    """The floor-level unit of a module: its sub-package, or its top-level module's name."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def test_every_import_points_to_the_same_floor_or_one_below():
    edges, _ = import_graph(REPO)
    floor = {unit: i for i, units in enumerate(LAYERS) for unit in units}
    units = {_unit(m) for m in edges} - {"nerfcbf_drake"}
    assert units - set(floor) == set(), "give each new sub-package or module a floor in LAYERS"
    upward = sorted(
        f"{module} imports {target}"
        for module, targets in edges.items()
        for target in targets
        if _unit(module) in floor
        and _unit(target) in floor
        and floor[_unit(target)] > floor[_unit(module)]
    )
    assert upward == []
