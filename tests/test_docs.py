"""The manual runs: every code block of the README and of docs/ executes, every recipe and
camera block parses, every relative link and anchor resolves inside the repository, and
no file points outside it.

Blocks run page by page, in order, in a fresh folder holding a link to ``scripts/``, with
a user cache folder holding the default table (built once per session)
and, for the README's movie example, the files ``psflut demo`` writes in
``psflut-demo/movie/`` (a small simulated scene of the same form). ``python`` blocks
share one namespace per page; in ``console`` blocks every ``$ `` line is a command
(``\\`` continues it) and must exit 0; ``toml`` blocks must load as a recipe or a camera;
``text`` blocks are file layouts and output, not code.
"""

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from psflut import Recipe
from psflut.camera import Camera
from psflut.io import write_movie_scene
from psflut.simulate import scmos_camera, simulate_movie

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "PYPI.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```([^\n`]*)\n(.*?)^```\s*$", re.S | re.M)
LANGUAGES = ("python", "console", "toml", "text")

#: Commands that take minutes, and the arguments that make them take seconds here. Each
#: must appear in the docs (checked), so this list cannot outlive what it stands for.
QUICK = {
    "psflut demo": "--n 20",
    "python scripts/bench_fit.py": "--n 600 --n-direct 2",
    "python scripts/bench_tables.py": "--n 200 --repeat 1",
    "python scripts/bench_direct.py": "--repeat 1",
    "python scripts/bench_localize.py": "--frames 4 --per-frame 4 --skip-compile-time",
    "python scripts/accuracy_fit.py": "--n 10 --defocus-step 500 --cases b100",
    "python scripts/paper/run_all.py": "--n 3 --coarse --only fig4",
    "python scripts/paper/fig3_cause.py": "--n 5 --coarse --bfgs-defocus 0",
    "psflut study table-resolution": "--quick --axes defocus_step_nm",
    "psflut build-tables tirf-na149-oil": "--validate-n 10",
    "psflut build-tables scope.toml": "--validate-n 10",
}
#: Commands not run here, and why.
NOT_RUN = {
    "scripts/demo.sh": "creates .venv and installs psflut, then runs psflut demo (run here)",
    "scripts/test.sh": "runs this suite",
    "pip install psflut": "installs from a package index; tests/test_packaging.py installs "
                          "the wheel into a fresh venv",
    "psflut demo --quick": "the first thing after the install above: run by "
                           "tests/test_packaging.py from the installed wheel",
    "scripts/check_picasso.sh": "installs Picasso from PyPI into .venv-picasso; run by hand",
    "psflut calibrate beads.tif --recipe default --z-first-nm -750 "
    "--z-step-nm 50 --camera camera.toml -o my-scope.toml --report my-scope.png":
        "needs a real bead stack; docs/calibration.md's Python block runs the same on a "
        "simulated one, tests/test_calibrate.py the command",
    "psflut build-tables my-scope.toml": "follows the calibration above",
    "psflut calibrate movie.tif --in-situ --recipe default --camera camera.toml "
    "-o in-sample.toml --report in-sample.png":
        "needs a real movie; tests/test_insitu.py runs the command on a simulated one",
    "psflut build-tables in-sample.toml": "follows the in-situ calibration above",
}


def blocks(page):
    """(language, code, line number) of every fenced block of a page."""
    text = page.read_text()
    for m in FENCE.finditer(text):
        yield m.group(1).strip(), m.group(2), text.count("\n", 0, m.start()) + 1


def commands(code):
    """The ``$ `` commands of a console block, continuation lines joined, comments cut."""
    out, current = [], None
    for line in code.splitlines():
        if current is not None:
            current += " " + line.strip().rstrip("\\").strip()
            if not line.rstrip().endswith("\\"):
                out.append(current)
                current = None
        elif line.startswith("$ "):
            cmd = line[2:].rstrip()
            if cmd.endswith("\\"):
                current = cmd.rstrip("\\").strip()
            else:
                out.append(cmd)
    assert current is None, "a console command ends with a continuation"
    return [re.sub(r"\s+#.*$", "", c) for c in out]


def _quick(cmd):
    """``cmd`` with the QUICK arguments of its program, and whether it is to run."""
    for prefix in NOT_RUN:
        if cmd == prefix:
            return None
    for prefix, extra in QUICK.items():
        if cmd == prefix or cmd.startswith(prefix + " "):
            return f"{cmd} {extra}"
    return cmd


@pytest.fixture(scope="session")
def demo_scene(tmp_path_factory):
    """A small movie, camera and orientation file like those of ``psflut demo``."""
    d = tmp_path_factory.mktemp("scene") / "psflut-demo" / "movie"
    camera = scmos_camera((64, 64), rng=3)
    movie, truth = simulate_movie(None, 6, (64, 64), per_frame=3, camera=camera, rng=4,
                                  angle_noise_deg=0.0)
    write_movie_scene(d, movie, truth, camera, noisy_orientations=False)
    return d.parent


@pytest.fixture
def workdir(tmp_path, default_cache, demo_scene, monkeypatch):
    (tmp_path / "scripts").symlink_to(ROOT / "scripts")
    shutil.copytree(demo_scene, tmp_path / "psflut-demo")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def check_toml(code, where):
    data = tomllib.loads(code)
    if "camera" in data:
        Camera.from_dict(data["camera"], source=where)
    else:
        Recipe.from_toml_text(code, source=where)


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_code_block_runs(page, workdir):
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}"
               f"{os.environ.get('PATH', '')}", MPLBACKEND="Agg")
    namespace = {"__name__": "__docs__"}
    for lang, code, line in blocks(page):
        where = f"{page.relative_to(ROOT)}:{line}"
        assert lang in LANGUAGES, f"{where}: a code block must say one of {LANGUAGES}"
        if lang == "python":
            exec(compile(code, where, "exec"), namespace)  # noqa: S102 - our own docs
        elif lang == "toml":
            check_toml(code, where)
        elif lang == "console":
            for cmd in commands(code):
                run = _quick(cmd)
                if run is None:
                    program = cmd.split()[0]
                    assert "/" not in program or (ROOT / program).exists(), where
                    continue
                res = subprocess.run(run, shell=True, cwd=workdir, env=env,
                                     capture_output=True, text=True, timeout=600)
                assert res.returncode == 0, f"{where}: {run}\n{res.stderr[-3000:]}"


def test_quick_and_skipped_commands_are_in_the_docs():
    shown = [c for page in PAGES for lang, code, _ in blocks(page) if lang == "console"
             for c in commands(code)]
    for prefix in (*QUICK, *NOT_RUN):
        assert any(c == prefix or c.startswith(prefix + " ") for c in shown), prefix


def _slug(heading):
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(page):
    return {_slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", page.read_text(), re.M)}


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_relative_links_resolve(page):
    text = FENCE.sub("", page.read_text())
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        assert dest.is_relative_to(ROOT), f"{page.name}: {target} leaves the repository"
        assert dest.exists(), f"{page.name}: {target} does not exist"
        if anchor:
            assert anchor in _anchors(dest), f"{page.name}: no heading for {target}"


def test_readme_is_the_front_door():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150
    setup = [c for lang, code, _ in blocks(ROOT / "README.md") if lang == "console"
             for c in commands(code)][:2]
    assert setup == ["scripts/demo.sh", "scripts/test.sh"]


def test_nothing_points_outside_the_repository():
    skip = {".git", ".venv", "build", "__pycache__"}
    hits = []
    for path in ROOT.rglob("*"):
        if skip & set(path.relative_to(ROOT).parts) or path.suffix not in (
                ".py", ".md", ".toml", ".sh", ".cfg", ".txt") or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        # spelled in pieces so that this file does not match itself
        if any(("shared" + "/" + s) in text for s in ("spec", "paper", "hooks")) \
                or (".." + "/shared") in text:
            hits.append(str(path.relative_to(ROOT)))
    assert not hits, hits


def test_fence_parser():
    code = "$ a \\\n    b\nout\n$ c  # comment\n"
    assert commands(code) == ["a b", "c"]
    assert _slug("3. The dipole's field in the pupil") == "3-the-dipoles-field-in-the-pupil"
