"""Counts how many of the library's public functions carry full type annotations (read from the
source with `ast`, nothing is imported) and prints the share per package.

    python tools/annotation_coverage.py                          # the whole library, --min 1.0
    python tools/annotation_coverage.py nerfcbf_drake/safety --min 1.0 --missing

Public: a module-level function or a method of a module-level (or nested) class whose name, and
whose module's and class's names, do not start with an underscore; `__init__` counts as public.
Functions nested inside functions are not counted. Annotated: every parameter except a method's
`self`/`cls` carries an annotation (`*args` and `**kwargs` included) and the function has a return
annotation, which `__init__` may leave out. Exit status: 1 when the share over all the given
paths is below `--min`, 0 otherwise.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = ROOT / "nerfcbf_drake"


@dataclass(frozen=True)
class Function:
    """One public function: where it is and whether it is fully annotated."""

    package: str
    qualname: str
    path: Path
    line: int
    annotated: bool


def is_public(name: str) -> bool:
    """Whether a function, class or module name counts as public (`__init__` does)."""
    return name == "__init__" or not name.startswith("_")


def is_annotated(node: ast.FunctionDef | ast.AsyncFunctionDef, *, is_method: bool) -> bool:
    """Whether every parameter (bar a method's self/cls) and the return are annotated."""
    args = node.args
    positional = [*args.posonlyargs, *args.args]
    is_static = any(isinstance(d, ast.Name) and d.id == "staticmethod" for d in node.decorator_list)
    if is_method and not is_static and positional:
        positional = positional[1:]
    params = [*positional, *args.kwonlyargs]
    params += [a for a in (args.vararg, args.kwarg) if a is not None]
    if any(p.annotation is None for p in params):
        return False
    return node.returns is not None or node.name == "__init__"


def _functions(
    body: Sequence[ast.stmt], prefix: str, *, in_class: bool
) -> Iterator[tuple[str, ast.FunctionDef | ast.AsyncFunctionDef, bool]]:
    for node in body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and is_public(node.name):
            yield prefix + node.name, node, in_class
        elif isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            yield from _functions(node.body, f"{prefix}{node.name}.", in_class=True)


def package_of(path: Path) -> str:
    """The dotted sub-package a module belongs to (top-level modules: the library itself)."""
    try:
        parts = path.resolve().relative_to(ROOT).parts
    except ValueError:
        parts = (path.parent.name, path.name)
    return ".".join(parts[:-1]) if len(parts) > 1 else parts[0]


def module_files(paths: Sequence[Path]) -> list[Path]:
    """The public `.py` modules under the given files and folders, sorted."""
    files: set[Path] = set()
    for path in paths:
        candidates = sorted(path.rglob("*.py")) if path.is_dir() else [path]
        base = path if path.is_dir() else path.parent
        for file in candidates:
            rel = file.relative_to(base).parts
            if all(is_public(p) or p == "__init__.py" for p in rel):
                files.add(file)
    return sorted(files)


def public_functions(path: Path) -> list[Function]:
    """The public functions of one module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = package_of(path)
    return [
        Function(package, f"{path.stem}.{name}", path, node.lineno, is_annotated(node, is_method=m))
        for name, node, m in _functions(tree.body, "", in_class=False)
    ]


def main(argv: Sequence[str] | None = None) -> int:
    """Prints the per-package share; returns 1 when the overall share is below --min."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="*", type=Path, default=[LIBRARY])
    parser.add_argument("--min", type=float, default=1.0, help="least overall share (0..1)")
    parser.add_argument("--missing", action="store_true", help="list the unannotated functions")
    args = parser.parse_args(argv)
    missing = [p for p in args.paths if not p.exists()]
    if missing:
        print(f"error: no such file or folder: {missing[0]}", file=sys.stderr)
        return 2
    functions = [f for file in module_files(args.paths) for f in public_functions(file)]
    if not functions:
        print("error: no public functions under the given paths", file=sys.stderr)
        return 2
    by_package: dict[str, list[Function]] = {}
    for f in functions:
        by_package.setdefault(f.package, []).append(f)
    width = max(len(p) for p in by_package)
    for package, group in sorted(by_package.items()):
        done = sum(f.annotated for f in group)
        print(f"{package:<{width}}  {done:4d}/{len(group):<4d} {done / len(group):7.1%}")
    done = sum(f.annotated for f in functions)
    share = done / len(functions)
    print(f"{'total':<{width}}  {done:4d}/{len(functions):<4d} {share:7.1%}  (min {args.min:.1%})")
    if args.missing:
        for f in functions:
            if not f.annotated:
                print(f"{f.path}:{f.line}: {f.qualname}")
    return 0 if share >= args.min else 1


if __name__ == "__main__":
    sys.exit(main())
