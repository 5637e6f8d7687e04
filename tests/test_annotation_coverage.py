"""`tools/annotation_coverage.py`: the library's public functions carry type hints.

The checker reads sources with `ast` (imports nothing), so these tests are fast.
"""

import importlib.util
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LIBRARY = REPO / "nerfcbf_drake"


@pytest.fixture(scope="module")
def coverage():
    spec = importlib.util.spec_from_file_location(
        "annotation_coverage", REPO / "tools" / "annotation_coverage.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # Its dataclass looks itself up there.
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def test_every_public_function_of_the_library_is_annotated(coverage, capsys):
    """The whole library is at 100 %: a public function added without type hints fails here,
    named (`--missing`)."""
    status = coverage.main([str(LIBRARY), "--min", "1.0", "--missing"])
    out = capsys.readouterr().out
    assert status == 0, out
    total = next(line for line in out.splitlines() if line.startswith("total"))
    done, count = (int(n) for n in total.split()[1].split("/"))
    assert count > 1000 and done == count  # Every module was read, and all are annotated.


def _module(tmp_path, text):
    path = tmp_path / "pkg" / "mod.py"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


def test_public_functions_and_what_counts_as_annotated(coverage, tmp_path):
    path = _module(
        tmp_path,
        """
        def full(x: int, *args: int, y: str = "", **kw: float) -> int: ...
        def no_return(x: int): ...
        def bare_args(x: int, *args) -> None: ...
        def _private(x): ...

        class Public:
            def __init__(self, a: int): ...
            def method(self, b: int) -> int:
                def nested(c): ...
                return b
            @classmethod
            def make(cls) -> "Public": ...
            @staticmethod
            def helper(value) -> int: ...
            def __repr__(self): ...
            def _hidden(self): ...

        class _Private:
            def method(self): ...
        """,
    )
    functions = {f.qualname: f.annotated for f in coverage.public_functions(path)}
    assert functions == {
        "mod.full": True,
        "mod.no_return": False,
        "mod.bare_args": False,
        "mod.Public.__init__": True,  # __init__ needs no return annotation.
        "mod.Public.method": True,  # self is not annotated; `nested` is not counted.
        "mod.Public.make": True,
        "mod.Public.helper": False,  # A staticmethod's first parameter is no self.
    }


def test_the_share_below_min_fails_and_each_package_is_printed(coverage, tmp_path, capsys):
    path = _module(
        tmp_path,
        """
        def a(x: int) -> int: ...
        def b(x): ...
        """,
    )
    assert coverage.main([str(path), "--min", "0.5"]) == 0
    assert coverage.main([str(path), "--min", "0.6", "--missing"]) == 1
    out = capsys.readouterr().out
    assert "pkg " in out and "1/2" in out
    assert out.rstrip().endswith("mod.b")  # --missing lists it, with its file and line.
    assert coverage.main([str(tmp_path / "absent.py")]) == 2
