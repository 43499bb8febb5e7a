"""Fault injection: damaged files of every kind psflut reads, SIGKILL and SIGTERM at
several points of ``localize`` and ``build-tables``, and a failing disk. Each must end
with one line naming the file and an exit status of 1 or 2, never a traceback, with
nothing lost (a resumed run equals an uninterrupted one) and nothing half written."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import tifffile

from psflut import PSFTable, build_table
from psflut.camera import CameraMaps
from psflut.cli import main
from psflut.io import read_localizations, write_movie_scene, write_rois
from psflut.simulate import simulate_movie

SHAPE = (48, 48)
SMALL = dict(roi_max_px=9, emitter_max_px=1.5, defocus_min_nm=-400.0, defocus_max_nm=400.0,
             defocus_step_nm=100.0)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A small table, a 24-frame movie with its camera and orientations."""
    d = tmp_path_factory.mktemp("world")
    table = build_table(progress=False, **SMALL).save(d / "t.h5")
    rng = np.random.default_rng(4)
    camera = CameraMaps(100 + rng.normal(0, 2, SHAPE), np.full(SHAPE, 2.0),
                        rng.uniform(2, 6, SHAPE))
    movie, truth = simulate_movie(None, 24, SHAPE, per_frame=2, camera=camera, rng=5,
                                  patch=15, angle_noise_deg=0.0)
    files = write_movie_scene(d, movie, truth, camera, noisy_orientations=False)
    return {"dir": d, "table": table, **files}


def _localize_args(w, out, *extra):
    return ["localize", str(w["movie"]), "--table", str(w["table"]), "--camera",
            str(w["camera"]), "--orientation", str(w["orientations"]), "-o", str(out),
            *extra]


def _one_line_error(capsys, argv, code=2, name=None):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == code, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    if name:
        assert name in err, err
    return err


def _cli(*args, preexec_fn=None, timeout=300, **popen):
    return subprocess.run([sys.executable, "-m", "psflut.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout,
                          preexec_fn=preexec_fn, **popen)


# -- damaged inputs --------------------------------------------------------------------------
def _truncate(src, dst, fraction):
    raw = Path(src).read_bytes()
    Path(dst).write_bytes(raw[: int(len(raw) * fraction)])
    return dst


def test_damaged_movies(world, tmp_path, capsys):
    data = np.load(world["movie"])
    tifffile.imwrite(tmp_path / "m.tif", data)
    tifffile.imwrite(tmp_path / "z.tif", data, compression="zlib")
    with pytest.warns(UserWarning, match="zero-size"):  # tifffile warns, and writes it
        tifffile.imwrite(tmp_path / "empty.tif", np.zeros((0, 48, 48), np.uint16))
    np.save(tmp_path / "obj.npy", np.array([object()] * 3), allow_pickle=True)
    with h5py.File(tmp_path / "m.h5", "w") as f:
        f["movie"] = data
    cases = [_truncate(tmp_path / "m.tif", tmp_path / "tm.tif", 0.5),
             _truncate(tmp_path / "z.tif", tmp_path / "tz.tif", 0.5),  # was read as 1 frame
             _truncate(tmp_path / "z.tif", tmp_path / "tz9.tif", 0.9),
             tmp_path / "empty.tif", tmp_path / "obj.npy",
             _truncate(world["movie"], tmp_path / "t.npy", 0.5),
             _truncate(tmp_path / "m.h5", tmp_path / "t.h5", 0.5)]
    for movie in cases:
        argv = _localize_args(world, tmp_path / "o.h5")
        argv[1] = str(movie)
        _one_line_error(capsys, argv, name=movie.name)


def test_damaged_camera_and_orientation_files(world, tmp_path, capsys):
    d = world["dir"]
    (tmp_path / "garbage.toml").write_bytes(b"\xff\xfe[camera\n")
    np.save(tmp_path / "rec.npy", np.zeros(SHAPE, dtype=[("a", "f4"), ("b", "f4")]))
    (tmp_path / "structured.toml").write_text(f'[camera]\noffset = "{tmp_path / "rec.npy"}"\n')
    with h5py.File(tmp_path / "map.h5", "w") as f:
        f["variance"] = np.ones(SHAPE)
    _truncate(tmp_path / "map.h5", tmp_path / "tmap.h5", 0.4)
    (tmp_path / "tmap.toml").write_text(f'[camera]\nvariance = "{tmp_path / "tmap.h5"}"\n')
    for cam, name in ((tmp_path / "garbage.toml", "garbage.toml"),
                      (tmp_path / "structured.toml", "rec.npy"),
                      (tmp_path / "tmap.toml", "tmap.h5")):
        argv = _localize_args(world, tmp_path / "o.h5")
        argv[argv.index("--camera") + 1] = str(cam)
        _one_line_error(capsys, argv, name=name)
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "header.csv").write_text("frame,x,y,theta,phi\n")
    (tmp_path / "negative.csv").write_text((d / "orientations.csv").read_text()
                                           + "-1,10,10,1.0,1.0\n")
    (tmp_path / "noise.csv").write_bytes(os.urandom(300))
    with h5py.File(tmp_path / "o.h5", "w") as f:
        for k in ("frame", "x", "y", "theta", "phi"):
            f[k] = np.zeros(5)
    _truncate(tmp_path / "o.h5", tmp_path / "to.h5", 0.5)
    for orient in ("empty.csv", "header.csv", "negative.csv", "noise.csv", "to.h5"):
        argv = _localize_args(world, tmp_path / "out.h5")
        argv[argv.index("--orientation") + 1] = str(tmp_path / orient)
        _one_line_error(capsys, argv, name=orient)


def test_damaged_tables_recipes_and_roi_files(world, tmp_path, capsys):
    raw = world["table"].read_bytes()
    with h5py.File(world["table"], "r") as f:
        ds = f["coefficients"]
        first = ds.id.get_chunk_info(0).byte_offset
        last = ds.id.get_chunk_info(ds.id.get_num_chunks() - 1)
        coefficients = range(first, last.byte_offset + last.size)
    rng = np.random.default_rng(2)
    outside = [p for p in rng.integers(0, len(raw), 400) if p not in coefficients][:80]
    bad = tmp_path / "flip.h5"
    for pos in outside:  # damaged metadata: an error naming the file, or the same table
        flipped = bytearray(raw)
        flipped[pos] ^= 1 << int(rng.integers(0, 8))
        bad.write_bytes(bytes(flipped))
        try:
            t = PSFTable.open(bad)
        except Exception as exc:  # noqa: BLE001 - the type is what is checked
            assert type(exc).__name__ == "TableError" and "flip.h5" in str(exc), repr(exc)
        else:
            assert np.array_equal(t.coefficients, PSFTable.open(world["table"]).coefficients)
    _one_line_error(capsys, ["validate", str(_truncate(world["table"], tmp_path / "t.h5",
                                                       0.6))], name="t.h5")
    for text in ("[optics]\npupil_samples = 1000001\n", "[table]\nsubsamples_per_node = 4096\n",
                 "[optics\nna = 0.7\n"):
        (tmp_path / "r.toml").write_text(text)
        _one_line_error(capsys, ["build-tables", str(tmp_path / "r.toml"), "-o",
                                 str(tmp_path / "r.h5")], name="r.toml")
    write_rois(tmp_path / "rois.h5", np.zeros((4, 9, 9)))
    _one_line_error(capsys, ["fit", str(_truncate(tmp_path / "rois.h5", tmp_path / "tr.h5",
                                                  0.5)), "--table", str(world["table"]),
                             "--theta", "1", "--phi", "1", "-o", str(tmp_path / "f.h5")],
                    name="tr.h5")
    with h5py.File(tmp_path / "huge.h5", "w") as f:  # a small file that declares 400 GB
        f.attrs.update(format="psflut-rois", format_version=1)
        f.create_dataset("rois", shape=(10 ** 8, 71, 71), dtype="f8", chunks=(1, 71, 71))
    _one_line_error(capsys, ["fit", str(tmp_path / "huge.h5"), "--table", str(world["table"]),
                             "--theta", "1", "--phi", "1", "-o", str(tmp_path / "f.h5")],
                    name="huge.h5")


def test_a_corrupt_part_is_named_and_redone(world, tmp_path, capsys):
    ref = tmp_path / "ref.h5"
    assert main(_localize_args(world, ref, "--chunk-frames", "1")) == 0
    out = tmp_path / "o.h5"
    parts = tmp_path / "o.h5.parts"
    assert _start_and_kill(_localize_args(world, out, "--chunk-frames", "1"), parts, 3)
    damaged = sorted(parts.glob("chunk_*.h5"))[0]
    _truncate(damaged, damaged, 0.5)
    foreign = parts / "chunk_000023.h5"  # a part of another run
    foreign.write_bytes(ref.read_bytes())
    capsys.readouterr()
    assert main(_localize_args(world, out, "--chunk-frames", "1", "--resume")) == 0
    err = capsys.readouterr().err
    assert f"redoing {damaged.name}: unreadable" in err and "redoing chunk_000023.h5" in err
    a, _ = read_localizations(ref)
    b, _ = read_localizations(out)
    for k in a:
        assert np.array_equal(a[k], b[k]), k


# -- signals -------------------------------------------------------------------------------
#: The CLI with every chunk slowed by 0.1 s, so that a run cannot finish between two
#: looks at its parts folder (a warm 24-chunk run takes ~0.1 s: racing it was flaky).
SLOW_CLI = """import sys, time
import psflut.localize.run as run
fast = run.process_chunk
def slow(*args, **kwargs):
    time.sleep(0.1)
    return fast(*args, **kwargs)
run.process_chunk = slow
from psflut.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _start_and_kill(argv, parts, n_parts, sig=signal.SIGKILL):
    """Start a (slowed) CLI run, send ``sig`` once ``n_parts`` parts exist (0: at once);
    returns (returncode, stderr), or None if the run ended first."""
    proc = subprocess.Popen([sys.executable, "-c", SLOW_CLI, *map(str, argv)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while n_parts and time.time() - t0 < 120 and len(list(parts.glob("chunk_*.h5"))) < n_parts:
        if proc.poll() is not None:
            proc.communicate()
            return None
        time.sleep(0.01)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


def _visible_files(folder):
    return sorted(p.name for p in Path(folder).iterdir() if not p.name.startswith("."))


@pytest.mark.parametrize("sig,n_parts", [(signal.SIGKILL, 0), (signal.SIGTERM, 4),
                                          (signal.SIGKILL, 12)])
def test_killed_localize_loses_and_half_writes_nothing(world, tmp_path, sig, n_parts):
    ref = tmp_path / "ref.h5"
    assert _cli(*_localize_args(world, ref, "--chunk-frames", "1")).returncode == 0
    before = _visible_files(tmp_path)
    out = tmp_path / "o.h5"
    killed = _start_and_kill(_localize_args(world, out, "--chunk-frames", "1"),
                             tmp_path / "o.h5.parts", n_parts, sig)
    assert killed, "the run finished before the signal"
    if sig == signal.SIGTERM:  # a clean stop: one line, the parts kept for --resume
        code, err = killed
        assert code == 130 and err.strip().endswith("interrupted (--resume continues)"), err
        assert "Traceback" not in err
        assert not list(tmp_path.glob(".*.part"))  # its temporary files removed
    assert not out.exists()  # never a half-written output
    assert set(_visible_files(tmp_path)) <= set(before) | {"o.h5.parts"}
    res = _cli(*_localize_args(world, out, "--chunk-frames", "1", "--resume"))
    assert res.returncode == 0, res.stderr
    a, _ = read_localizations(ref)
    b, _ = read_localizations(out)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert not (tmp_path / "o.h5.parts").exists()


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_build_tables_leaves_the_old_table(world, tmp_path, sig):
    recipe = tmp_path / "r.toml"
    recipe.write_text("[table]\n" + "\n".join(f"{k} = {float(v) if '.' in str(v) else v}"
                                              for k, v in SMALL.items()) +
                      "\nnodes_per_px = 4\nsubsamples_per_node = 12\n")
    out = tmp_path / "r.h5"
    out.write_bytes(b"an earlier file the build must not half overwrite")
    proc = subprocess.Popen([sys.executable, "-m", "psflut.cli", "build-tables", str(recipe),
                             "-o", str(out), "--overwrite"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().startswith("building")  # killed while it tabulates
    time.sleep(0.5)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the build finished before the signal")
    assert out.read_bytes() == b"an earlier file the build must not half overwrite"
    if sig == signal.SIGTERM:
        assert proc.returncode == 130 and err.strip().endswith("interrupted"), err
        assert not list(tmp_path.glob(".*.part"))


# -- a failing disk --------------------------------------------------------------------------
def _file_size_limit(limit):
    def preexec():
        import resource
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return preexec


def test_a_full_disk_gives_one_line_and_no_half_file(world, tmp_path):
    warm = _cli(*_localize_args(world, tmp_path / "warm.h5"))  # compiled kernels cached
    assert warm.returncode == 0, warm.stderr
    out = tmp_path / "o.h5"
    res = _cli(*_localize_args(world, out, "--chunk-frames", "24"),
               preexec_fn=_file_size_limit(20_000))
    assert res.returncode == 2, res.stderr
    _assert_one_error_line(res.stderr)
    assert "File too large" in res.stderr or "No space" in res.stderr, res.stderr
    assert not out.exists() and not list(tmp_path.glob(".*.part"))
    res = _cli("build-tables", "default",
               "-o", tmp_path / "t.h5", "--validate-n", "0",
               preexec_fn=_file_size_limit(200_000))
    assert res.returncode == 2, res.stderr
    _assert_one_error_line(res.stderr)
    assert not (tmp_path / "t.h5").exists() and not list(tmp_path.glob(".*.part"))


def _assert_one_error_line(stderr):
    """Progress bars aside, stderr holds one line: the error."""
    assert "Traceback" not in stderr, stderr
    errors = [ln for ln in stderr.splitlines() if ln.startswith("psflut ")]
    assert len(errors) == 1 and "error" in errors[0], stderr
