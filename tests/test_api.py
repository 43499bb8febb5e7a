"""The package's front: the top-level API, built-in recipes, the user cache folder, and
the warm-up that keeps one-time compilation out of every printed speed."""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import psflut
from psflut import recipes
from psflut._files import cache_dir
from psflut.cli import main
from psflut.errors import ConfigError, InputError, TableError
from psflut.recipe import Recipe
from psflut.table import PSFTable, cached_table_path, open_table, table_path


def test_import_is_light_and_every_public_name_resolves():
    code = ("import sys, psflut; heavy = [m for m in ('numba', 'scipy', 'h5py', 'matplotlib')"
            " if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "[]", out.stderr
    for name in psflut.__all__:
        assert getattr(psflut, name) is not None, name
    assert psflut.open_table is open_table and psflut.crb_table.__module__ == "psflut.crb"
    # psflut.localize is the module (psflut.localize.localize, its settings) and callable
    assert callable(psflut.localize) and psflut.localize.localize.__name__ == "localize"
    with pytest.raises(AttributeError):
        psflut.no_such_name  # noqa: B018


def test_one_default_parameter_set():
    import inspect

    for f in (psflut.fit_rois, psflut.fit_direct, psflut.crb_table, psflut.crb_direct):
        assert inspect.signature(f).parameters["params"].default == "xydNb", f.__name__


def test_built_in_recipes_by_name(tmp_path, monkeypatch):
    assert set(recipes.names()) == {"paper-na07-astig75", "paper-na07-astig75-roi41",
                                    "tirf-na149-oil"}
    assert Recipe.from_toml("default") == Recipe() == Recipe.from_toml("paper-na07-astig75")
    assert psflut.OpticalSystem.from_toml("tirf-na149-oil").na == 1.49
    wide = Recipe.from_toml("paper-na07-astig75-roi41")
    assert wide.optics == Recipe().optics and wide.table.roi_max_px == 41
    with pytest.raises(ConfigError, match="nor a built-in recipe.*psflut recipe --list"):
        Recipe.from_toml("no-such-recipe")
    # a file of that name in the current folder wins over the built-in
    monkeypatch.chdir(tmp_path)
    Path("default").write_text(Recipe().replace_table(roi_max_px=9).to_toml_text())
    assert Recipe.from_toml("default").table.roi_max_px == 9


def test_recipe_command_lists_and_writes(tmp_path, capsys):
    assert main(["recipe", "--list"]) == 0
    listing = capsys.readouterr().out
    for name in recipes.names():
        assert name in listing
    assert "(= default)" in listing
    out = tmp_path / "mine.toml"
    assert main(["recipe", "default", "-o", str(out)]) == 0
    assert Recipe.from_toml(out) == Recipe()
    assert out.read_text() == recipes.text("default")
    assert main(["recipe", "default", "-o", str(out)]) == 2  # never over an earlier file
    assert "exists" in capsys.readouterr().err
    assert main(["recipe", "nope"]) == 2
    assert "no built-in recipe 'nope'" in capsys.readouterr().err


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("PSFLUT_CACHE", str(tmp_path / "c"))
    assert cache_dir() == tmp_path / "c"
    path = cached_table_path("default")
    assert path.parent == tmp_path / "c" / "tables"
    assert path.name == f"paper-na07-astig75-{Recipe().sha256()[:12]}.h5"
    monkeypatch.delenv("PSFLUT_CACHE")
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "psflut"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")  # the spec: absolute only
    assert cache_dir() == Path.home() / ".cache" / "psflut"


def test_a_recipe_name_is_its_cached_table(default_cache, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert table_path("default") == default_cache
    assert open_table("default").sha256 == PSFTable.open(default_cache).sha256
    assert not list(tmp_path.iterdir())  # nothing written into the current folder
    with pytest.raises(TableError, match="a recipe, not a table.*build-tables"):
        table_path("scope.toml")
    with pytest.raises(TableError, match="no such table file; build one with psflut "
                                         "build-tables RECIPE"):
        table_path("missing.h5")


def test_a_built_in_name_builds_its_table_once_into_the_cache(tmp_path, monkeypatch):
    """The first use of a built-in recipe's name builds its table (here a small recipe
    stands in for the default, to keep this fast), later uses reuse the same file."""
    monkeypatch.setenv("PSFLUT_CACHE", str(tmp_path / "cache"))
    small = Recipe().replace_table(roi_max_px=9, emitter_max_px=1.0, defocus_min_nm=-200.0,
                                   defocus_max_nm=200.0, defocus_step_nm=100.0)
    monkeypatch.setattr(recipes, "text", lambda name: small.to_toml_text())
    lines = []
    path = table_path("default", echo=lines.append, progress=False)
    assert path.is_file() and path.parent == tmp_path / "cache" / "tables"
    assert PSFTable.open(path).recipe == small and any("building" in s for s in lines)
    stamp = path.stat().st_mtime_ns
    assert table_path("default", echo=lines.append, progress=False) == path
    assert path.stat().st_mtime_ns == stamp
    assert (path.parent / "MANIFEST").read_text().count(path.name) == 1
    # a damaged cached table is built again by open_table (and only then)
    path.write_bytes(path.read_bytes()[:1000])
    lines.clear()
    assert open_table("default", echo=lines.append, progress=False).recipe == small
    assert any(s.startswith(f"rebuilding {path}") for s in lines), lines
    assert PSFTable.open(path).recipe == small


def test_fit_result_columns_and_dataframe(default_table_file):
    table = PSFTable.open(default_table_file)
    rois, _ = psflut.simulate_rois(table.optics, 3, 1.0, 0.5, 0.0, 1e5, background=10.0,
                                   rng=1, roi=17)
    res = psflut.fit_rois(table, rois, 1.0, 0.5)
    cols = res.columns()
    assert np.array_equal(cols["x_nm"], res.x_nm) and np.array_equal(cols["crb_x"],
                                                                       res.crb["x"])
    assert all(v.shape == (3,) for v in cols.values())
    try:
        import pandas  # noqa: F401 - optional
    except ImportError:
        with pytest.raises(InputError, match="needs pandas"):
            res.to_pandas()
    else:
        frame = res.to_pandas()
        assert list(frame.columns) == list(cols) and len(frame) == 3


def test_warm_up_covers_what_the_timed_runs_call(default_table_file):
    """After the warm-up, the calls a timed run makes compile and load nothing: every
    kernel has one type signature per use (no read-only / writable twins), and the
    warm-up reaches the serial and the parallel fitter alike."""
    from psflut._warmup import one_time, warm_up_all
    from psflut.camera import CameraMaps

    table = PSFTable.open(default_table_file)
    warm_up_all(table, echo=lambda *a: None)
    lines = []
    rng = np.random.default_rng(3)
    with one_time(lines.append) as out:
        for n in (1, 5, 30):
            theta = np.arccos(rng.uniform(0, 1, n))
            phi = rng.uniform(0, 2 * math.pi, n)
            rois, _ = psflut.simulate_rois(table.optics, n, theta, phi, -100.0, 5e4,
                                           background=20.0, rng=rng, oversampling=3)
            psflut.fit_rois(table, rois, 1.0, 0.5)
            psflut.fit_rois(table, rois, theta, phi)
            cam = CameraMaps(np.full((17, 17), 100.0), np.full((17, 17), 2.0),
                             np.full((17, 17), 4.0))
            psflut.fit_rois(table, 2.0 * rois + 100.0, theta, phi, camera=cam)
            psflut.fit_orientation(table, rois)
            psflut.fit_orientation(table, rois, params="xydNb+thetaphi+gamma")
            psflut.crb_table(table, theta, phi, 0.0, 0.0, -100.0, 5e4, 20.0)
            start = np.zeros((n, 8))
            start[:, 3:7] = np.stack([np.full(n, 5e4), np.full(n, 20.0), theta, phi], 1)
            c = np.full(n, 8)
            psflut.fit_groups(table, rois, np.arange(n) // 2, np.arange(n) // 2, c, c, start)
    assert out["compiled"] == 0 and out["loaded"] == 0 and not lines, out


def test_help_shows_every_default():
    """Every option with a default says it in its --help text."""
    import argparse

    from psflut.cli import build_parser

    def parsers(p):
        yield p
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    yield from parsers(sub)

    missing = []
    for p in parsers(build_parser()):
        for a in p._actions:
            if a.help in (None, argparse.SUPPRESS) or not a.option_strings:
                continue
            if a.default not in (None, False, argparse.SUPPRESS) and "default" not in a.help:
                missing.append(f"{p.prog} {a.option_strings[-1]}")
    assert not missing, missing


def test_deprecated_b_of_the_cli_warns(tmp_path, capsys):
    out = tmp_path / "s.h5"
    assert main(["simulate", "-o", str(out), "--n", "2", "--b", "3", "--roi", "7"]) == 0
    assert "--background 9" in capsys.readouterr().err
    assert main(["simulate", "-o", str(tmp_path / "t.h5"), "--b", "3", "--background",
                 "9"]) == 2


def test_environment_is_this_sessions_cache():
    """The suite never writes into the user's own cache folder."""
    assert "psflut-test-cache-" in os.environ["PSFLUT_CACHE"]
