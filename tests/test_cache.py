"""The cache directory: one variable names it, unusable folders are refused before a build."""

import logging
import os

import pytest
from box_rooms import write_box_room_obj

from nerfcbf_drake import cache
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.nerf import build
from nerfcbf_drake.nerf.map import NerfMap
from nerfcbf_drake.scenes.scene import load_scene

ROOT = os.geteuid() == 0  # Root writes into read-only (mode 0o555) directories anyway.


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    for name in (cache.CACHE_ENV, cache.DEPRECATED_CACHE_ENV, "XDG_CACHE_HOME"):
        monkeypatch.delenv(name, raising=False)


def test_one_variable_names_the_root_and_the_old_one_is_a_deprecated_alias(
    tmp_path, monkeypatch, caplog
):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache.cache_root() == tmp_path / "home" / ".cache" / "nerfcbf_drake"
    monkeypatch.setenv(cache.DEPRECATED_CACHE_ENV, str(tmp_path / "old"))
    with caplog.at_level(logging.WARNING):
        assert cache.cache_root() == tmp_path / "old"
    assert cache.CACHE_ENV in caplog.text and "deprecated" in caplog.text
    monkeypatch.setenv(cache.CACHE_ENV, str(tmp_path / "new"))
    assert cache.cache_root() == tmp_path / "new"  # The new name wins.
    assert cache.cache_dir("maps") == tmp_path / "new" / "maps"
    assert (tmp_path / "new" / "maps").is_dir()
    # Every user of the cache reads the same root.
    assert build.default_cache_dir() == tmp_path / "new" / "maps"


def test_a_file_in_the_way_is_a_user_error_naming_the_variable(tmp_path, monkeypatch):
    blocker = tmp_path / "cache_file"
    blocker.write_text("not a directory")
    monkeypatch.setenv(cache.CACHE_ENV, str(blocker))
    with pytest.raises(UserError, match=f"{blocker} is a file.*{cache.CACHE_ENV}"):
        cache.cache_dir("maps")


@pytest.mark.skipif(ROOT, reason="root ignores directory permissions")
def test_a_read_only_directory_is_a_user_error(tmp_path, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    monkeypatch.setenv(cache.CACHE_ENV, str(ro))
    try:
        with pytest.raises(UserError, match="not writable"):
            cache.cache_dir("maps")
    finally:
        ro.chmod(0o755)


def test_a_directory_that_refuses_writes_is_a_user_error(tmp_path, monkeypatch):
    """The same path as a read-only directory, also under root (which ignores modes): the
    write probe fails with EACCES, as it does for a read-only mount or mode 0o555."""
    import tempfile

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setenv(cache.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)
    with pytest.raises(
        UserError,
        match=r"cache directory .* is not writable \(Permission "
        f"denied\\); set {cache.CACHE_ENV}",
    ):
        cache.cache_dir("maps")


def test_map_build_refuses_an_unusable_cache_before_building(tmp_path, monkeypatch):
    scene = load_scene(write_box_room_obj(tmp_path / "scene"))
    blocker = tmp_path / "cache_file"
    blocker.write_text("")
    monkeypatch.setenv(cache.CACHE_ENV, str(blocker))

    def no_build(*args, **kwargs):
        raise AssertionError("built a map it could not keep")

    monkeypatch.setattr(build, "build_map", no_build)
    with pytest.raises(UserError, match=f"map cache directory .*{cache.CACHE_ENV}"):
        build.ensure_map(scene, progress=False)


def test_a_built_map_that_cannot_be_saved_is_kept(tmp_path, monkeypatch, caplog):
    scene = load_scene(write_box_room_obj(tmp_path / "scene"))
    monkeypatch.setenv(cache.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    built = NerfMap.for_scene(scene)
    monkeypatch.setattr(build, "build_map", lambda *a, **k: built)
    real_save = build.save_map
    cache_maps = tmp_path / "cache" / "maps"

    def save_fails_in_cache(nerf_map, path):
        if path.parent == cache_maps:  # e.g. the disk filled up during the build.
            raise OSError(28, "No space left on device")
        return real_save(nerf_map, path)

    monkeypatch.setattr(build, "save_map", save_fails_in_cache)
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)  # Re-read TMPDIR.
    with caplog.at_level(logging.WARNING):
        got = build.ensure_map(scene, progress=False)
    saved = tmp_path / "tmp" / build.cached_map_path(scene).name
    assert saved.is_file() and str(saved) in caplog.text
    assert got.scene["sha256"] == built.scene["sha256"]

    monkeypatch.setattr(build, "save_map", lambda *a: (_ for _ in ()).throw(OSError("ro")))
    with caplog.at_level(logging.WARNING):
        got = build.ensure_map(scene, progress=False)
    assert got is built and "only in memory" in caplog.text
