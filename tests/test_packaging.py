"""psflut as a user gets it: the wheel built from this checkout, installed into a fresh
virtual environment and run from an empty folder, far from the repository."""

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, **kwargs):
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kwargs)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """The wheel, built without the network (this environment's setuptools)."""
    if not (ROOT / "pyproject.toml").is_file():
        pytest.skip("not a source tree")
    dist = tmp_path_factory.mktemp("dist")
    r = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
              "--quiet", "-w", dist, ROOT])
    assert r.returncode == 0, r.stderr
    return next(dist.glob("psflut-*.whl"))


def test_wheel_holds_the_recipes_and_the_licence(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    for recipe in ("paper-na07-astig75", "paper-na07-astig75-roi41", "tirf-na149-oil"):
        assert f"psflut/recipes/{recipe}.toml" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("METADATA")))
    assert b"License-Expression: BSD-3-Clause" in meta
    # only the package: no tests, tables, caches or repository paths
    assert all(n.startswith(("psflut/", "psflut-")) for n in names)
    assert not any(n.endswith((".h5", ".pyc", ".nbi", ".nbc")) for n in names)


def test_installed_wheel_runs_the_demo_from_an_empty_folder(wheel, tmp_path,
                                                            default_table_file):
    env = tmp_path / "venv"
    venv.create(env, with_pip=True)
    py = env / "bin" / "python"
    site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])
                .stdout.strip())
    # The dependencies come from this environment, not the network: its site-packages
    # after the new one's on the path (a .pth line; the hook of an editable psflut
    # there is not run, so the only psflut is the wheel's).
    (site / "_psflut_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    r = _run([py, "-m", "pip", "install", "--no-deps", "--no-index", "--quiet", wheel])
    assert r.returncode == 0, r.stderr
    # The checkout's compiled kernels, when it has them, as numba's cache of the installed
    # copy (keyed on the kernel sources, which are the same): the test then costs no
    # second compilation; without them the demo compiles, and says so.
    built = ROOT / "psflut" / "_kernels" / "__pycache__"
    dest = site / "psflut" / "_kernels" / "__pycache__"
    dest.mkdir(exist_ok=True)
    for f in built.glob("*.nb[ic]") if built.is_dir() else ():
        shutil.copy(f, dest / f.name)
    cache = tmp_path / "cache"
    work = tmp_path / "empty"
    work.mkdir()
    run_env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "NUMBA_"))}
    run_env.update(PSFLUT_CACHE=str(cache), NUMBA_NUM_THREADS="2")
    where = _run([py, "-c", "import psflut, psflut.table as t; print(psflut.__file__); "
                  "print(t.cached_table_path('default'))"], cwd=work, env=run_env)
    assert where.returncode == 0, where.stderr
    installed, cached = where.stdout.split()
    assert Path(installed).is_relative_to(env), "imported psflut is not the wheel's"
    Path(cached).parent.mkdir(parents=True)
    shutil.copy(default_table_file, cached)  # the default table, as a first run built it

    r = _run([env / "bin" / "psflut", "recipe", "--list"], cwd=work, env=run_env)
    assert r.returncode == 0 and "tirf-na149-oil" in r.stdout, r.stderr
    r = _run([env / "bin" / "psflut", "demo", "--quick"], cwd=work, env=run_env)
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    one_time = [line for line in out.splitlines()
                if line.startswith(("compiled the numba kernels", "loaded the compiled"))]
    assert len(one_time) == 1, out
    assert f"table {cached}: reused" in out
    assert "fits/s with the table" in out and "localizations/s" in out
    # the demo wrote into its own folder only
    assert sorted(p.name for p in work.iterdir()) == ["psflut-demo"]
    assert (work / "psflut-demo" / "example_psfs.png").is_file()
