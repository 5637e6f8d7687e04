"""Packaging: every package of the checkout is installed, and the shipped assets are package
data found through `importlib.resources` (nerfcbf_drake/assets.py), not from the repository."""

from pathlib import Path

import pytest

from nerfcbf_drake import assets
from nerfcbf_drake.scenes.scene import DEFAULT_SCENE_PATH

REPO = Path(__file__).resolve().parents[1]
tomllib = pytest.importorskip("tomllib")  # Python >= 3.11.


def _pyproject():
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_package_is_listed():
    on_disk = {
        ".".join(p.parent.relative_to(REPO).parts)
        for top in ("nerfcbf_drake", "diagrams")
        for p in (REPO / top).rglob("__init__.py")
    }
    listed = set(_pyproject()["packages"])
    assert on_disk - listed == set(), "add these packages to pyproject.toml"
    assert listed - on_disk == {assets.MODELS_PACKAGE}


def test_shipped_assets_are_package_data():
    setuptools = _pyproject()
    assert setuptools["package-dir"][assets.MODELS_PACKAGE] == "models"
    patterns = setuptools["package-data"][assets.MODELS_PACKAGE]
    shipped = [p for p in (REPO / "models").rglob("*") if p.is_file() and p.suffix != ".py"]
    assert len(shipped) >= 5
    for path in shipped:  # Each shipped file matches a package-data pattern.
        rel = path.relative_to(REPO / "models")
        assert any(rel.match(pattern) for pattern in patterns), rel
    assert (REPO / "models" / "__init__.py").is_file()  # Editable installs need a package.
    assert assets.models_dir().resolve() == (REPO / "models").resolve()
    assert DEFAULT_SCENE_PATH == assets.room1_dir() / "room1.obj" and DEFAULT_SCENE_PATH.is_file()
    assert assets.room1_map_path().is_file()


def test_shipped_campaign_suites_are_package_data():
    from nerfcbf_drake.campaign.suite import SUITES_DIR, shipped_suites

    patterns = _pyproject()["package-data"]["nerfcbf_drake.campaign"]
    files = sorted(SUITES_DIR.glob("*"))
    assert {"full", "paper"} <= set(shipped_suites())
    for path in files:  # Anything in suites/ is a suite the wheel must carry.
        rel = path.relative_to(SUITES_DIR.parent)
        assert any(rel.match(pattern) for pattern in patterns), rel


def _copy_checkout(dst):
    """The files a clean clone has (tracked, or not ignored), without build outputs."""
    import shutil
    import subprocess

    try:
        listed = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
            cwd=REPO,
            check=True,
            capture_output=True,
            text=True,
        ).stdout.split("\n")
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("needs a git checkout")
    for rel in filter(None, listed):
        if (REPO / rel).is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, dst / rel)
    return dst


@pytest.mark.slow
def test_non_editable_install_runs_from_anywhere_with_the_shipped_map(tmp_path):
    """`pip install <checkout>` (no -e), then the main job from another directory: it finds the
    installed package, the shipped Room1 and its map, and builds nothing."""
    import importlib.util
    import json
    import os
    import subprocess
    import sys
    import sysconfig
    import zipfile

    setuptools = pytest.importorskip("setuptools")
    version = tuple(int(p) for p in setuptools.__version__.split(".")[:2])
    if version < (70, 1) and importlib.util.find_spec("wheel") is None:
        pytest.skip("building a wheel offline needs setuptools >= 70.1 or the wheel package")
    source = _copy_checkout(tmp_path / "checkout")
    wheels = tmp_path / "wheels"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(wheels),
            str(source),
        ],
        check=True,
        timeout=600,
    )
    (wheel,) = wheels.glob("nerfcbf_drake-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    shipped = {
        f"nerfcbf_drake/models/{p.relative_to(REPO / 'models').as_posix()}"
        for p in (REPO / "models").rglob("*")
        if p.is_file() and p.suffix != ".pyc"
    }
    assert shipped - names == set()  # Every asset is in the wheel, map included.
    suites = {
        f"nerfcbf_drake/campaign/suites/{p.name}"
        for p in (REPO / "nerfcbf_drake" / "campaign" / "suites").glob("*.yaml")
    }
    assert suites and suites - names == set()  # The shipped campaign suites too.
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = str(venv / "bin" / "python")
    # The test's own environment lends the new one its dependencies (drake, torch, ...): its
    # site-packages go on the new one's path through a .pth file. `venv --system-site-packages`
    # would not do: run inside a virtual environment, it inherits the base interpreter's
    # packages, not this environment's. Only the paths are added, so this environment's own
    # (editable) install of the project is not: the wheel's copy is the one imported.
    new_site = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    ours = {sysconfig.get_paths()[key] for key in ("purelib", "platlib")}
    Path(new_site, "_test_environment.pth").write_text("\n".join(sorted(ours)) + "\n")
    subprocess.run(
        [python, "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
        check=True,
        timeout=300,
    )

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    cache = tmp_path / "cache"
    cache.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["NERFCBF_CACHE_DIR"] = str(cache)
    found = subprocess.run(
        [
            python,
            "-c",
            "import nerfcbf_drake.assets as a, diagrams.room1_teleop as r; "
            "print(a.__file__); print(r.__file__); print(a.room1_map_path())",
        ],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
    )
    assert found.returncode == 0, found.stderr
    where = found.stdout.split()
    site = str(venv / "lib")
    assert all(path.startswith(site) for path in where), where  # Not the checkout's copy.
    run = subprocess.run(
        [
            python,
            "-m",
            "diagrams.room1_teleop",
            "--headless",
            "--policy",
            "forward",
            "--duration",
            "1",
            "--out",
            "run",
        ],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    metrics = json.loads((elsewhere / "run" / "metrics.json").read_text())
    assert (metrics["scene"], metrics["predictor"], metrics["steps"]) == ("room1", "nerf", 10)
    assert list(cache.rglob("*")) == []  # No scene conversion, no map build.
