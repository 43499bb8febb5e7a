"""Hostile and odd inputs, round two: files that point elsewhere, configuration files that
are pipes or devices, implausible numbers, half floats. Each fails on the code before it
(a traceback, a hang, data read from files the user never named) and must now end with
one line naming the file or key, or work exactly."""

import os
import subprocess
import sys
from fractions import Fraction

import h5py
import numpy as np
import pytest
import tifffile

from psflut import ConfigError, InputError, OpticalSystem
from psflut.camera import Camera, CameraMaps
from psflut.cli import main
from psflut.io import read_localizations, read_rois, write_rois
from psflut.movie import open_movie
from psflut.optics import MAX_NOLL
from psflut.pupil import noll_to_nm, zernike_noll
from psflut.recipe import TableConfig
from psflut.simulate import simulate_movie, simulate_rois
from psflut.table import PSFTable

SHAPE = (40, 40)


def _one_line(capsys, argv, *needles):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err
    return err


def _last_line(capsys, argv, *needles):
    """Exit 2, no traceback, and the error as the last line (after progress bars)."""
    rc = main(argv)
    err = capsys.readouterr().err
    last = err.replace("\r", "\n").strip().splitlines()[-1]
    assert rc == 2 and "Traceback" not in err, err
    for needle in needles:
        assert needle in last, err
    return last


@pytest.fixture(scope="module")
def scene(tmp_path_factory, default_table_file):
    d = tmp_path_factory.mktemp("hostile")
    movie, truth = simulate_movie(None, 4, SHAPE, per_frame=1, camera=None, rng=3, patch=15,
                                  angle_noise_deg=0.0, oversampling=3)
    return d, movie, truth, default_table_file


# -- row 1: half floats ------------------------------------------------------------------
def test_float16_movies_localize_as_their_exact_float32_values(scene, tmp_path):
    """float16 has no kernel; every float16 value is a float32, so the movie is read as
    float32 and gives exactly the localizations of that float32 movie."""
    d, movie, _, table = scene
    half = movie.astype(np.float16)
    np.save(tmp_path / "m16.npy", half)
    np.save(tmp_path / "m32.npy", half.astype(np.float32))
    tifffile.imwrite(tmp_path / "m16.tif", half, photometric="minisblack")
    with h5py.File(tmp_path / "m16.h5", "w") as f:
        f["movie"] = half
    for name in ("m16.npy", "m16.tif", "m16.h5"):
        frames = open_movie(tmp_path / name).read(0, 2, dtype=None)
        assert frames.dtype == np.float32
        np.testing.assert_array_equal(frames, half[:2].astype(np.float32))
    out = {}
    for name in ("m16.npy", "m32.npy"):
        assert main(["localize", str(tmp_path / name), "--table", str(table), "--theta", "1",
                     "--phi", "0.5", "-o", str(tmp_path / f"{name}.h5")]) == 0
        out[name] = read_localizations(tmp_path / f"{name}.h5")[0]
    for k in out["m32.npy"]:
        np.testing.assert_array_equal(out["m16.npy"][k], out["m32.npy"][k])


# -- row 6: TIFFs that are not one stack ---------------------------------------------------
def test_tiffs_of_several_series_or_unequal_pages_are_refused(tmp_path, capsys):
    with tifffile.TiffWriter(tmp_path / "unequal.tif") as tw:
        for shape in ((32, 32), (40, 40), (32, 32)):
            tw.write(np.zeros(shape, np.uint16))
    with tifffile.TiffWriter(tmp_path / "two.tif") as tw:
        tw.write(np.zeros((3, 32, 32), np.uint16), photometric="minisblack")
        tw.write(np.zeros((2, 16, 16), np.uint16), photometric="minisblack")
    for name in ("unequal.tif", "two.tif"):
        with pytest.raises(InputError, match="image series"):
            open_movie(tmp_path / name)
    tifffile.imwrite(tmp_path / "one.tif", np.zeros((3, 32, 32), np.uint16),
                     photometric="minisblack")
    assert open_movie(tmp_path / "one.tif").n_frames == 3


# -- row 4: angles -----------------------------------------------------------------------
@pytest.mark.parametrize("text", ["pi/0", "inf", "nan", "1e999"])
def test_impossible_angles_are_one_line(text, tmp_path):
    out = subprocess.run([sys.executable, "-m", "psflut.cli", "simulate", "-o",
                          str(tmp_path / "x.h5"), "--theta", text], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "angle" in out.stderr


# -- row 5: configuration files that are not files ---------------------------------------
def test_toml_inputs_must_be_small_regular_files(tmp_path, capsys):
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    zero = tmp_path / "zero.toml"
    zero.symlink_to("/dev/zero")
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (2 << 20) + "\n")
    for path in (fifo, zero):
        _one_line(capsys, ["build-tables", str(path)], str(path), "not a regular file")
        with pytest.raises(ConfigError, match="not a regular file"):
            Camera.from_toml(path)
    _one_line(capsys, ["simulate", "--optics", str(big), "-o", str(tmp_path / "x.h5")],
              "larger than 1 MiB")


# -- rows 7, 8: HDF5 files that are not self-contained -------------------------------------
def _external_variants(tmp_path, data, name):
    """(label, path) of HDF5 files whose dataset ``name`` lives outside them."""
    src = tmp_path / "source.h5"
    with h5py.File(src, "w") as f:
        f[name] = data
    raw = tmp_path / "raw.bin"
    np.ascontiguousarray(data).tofile(raw)
    out = []
    p = tmp_path / "extlink.h5"
    with h5py.File(p, "w") as f:
        f[name] = h5py.ExternalLink(str(src), name)
    out.append(("external link", p))
    p = tmp_path / "extraw.h5"
    with h5py.File(p, "w") as f:
        f.create_dataset(name, shape=data.shape, dtype=data.dtype,
                         external=[(str(raw), 0, h5py.h5f.UNLIMITED)])
    out.append(("stored outside", p))
    p = tmp_path / "virtual.h5"
    layout = h5py.VirtualLayout(shape=data.shape, dtype=data.dtype)
    layout[...] = h5py.VirtualSource(str(tmp_path / "missing.h5"), name, shape=data.shape)
    with h5py.File(p, "w") as f:
        f.create_virtual_dataset(name, layout, fillvalue=0)
    out.append(("virtual", p))
    return out


def test_hdf5_movies_with_data_elsewhere_are_refused(scene, tmp_path, capsys):
    d, movie, _, table = scene
    for label, path in _external_variants(tmp_path, movie.astype(np.float32), "movie"):
        with pytest.raises(InputError, match=label):
            open_movie(path)
        _one_line(capsys, ["localize", str(path), "--table", str(table), "--theta", "1",
                           "--phi", "0.5", "-o", str(tmp_path / f"{path.stem}_locs.h5")],
                  str(path), "self-contained")
        assert not list(tmp_path.glob("*_locs.h5*"))  # no parts folder left behind


def test_tables_roi_files_and_camera_maps_with_data_elsewhere_are_refused(
        default_table_file, tmp_path, capsys):
    # a table whose coefficients are an external link to a real table's
    with h5py.File(default_table_file, "r") as f:
        names = list(f)
    linked = tmp_path / "linked.h5"
    with h5py.File(default_table_file, "r") as src, h5py.File(linked, "w") as dst:
        for k, v in src.attrs.items():
            dst.attrs[k] = v
        for k in names:
            if k == "coefficients":
                dst[k] = h5py.ExternalLink(str(default_table_file), k)
            else:
                src.copy(src[k], dst, k)
    with pytest.raises(InputError, match="external link"):
        PSFTable.open(linked)
    # a ROI file whose ROIs are stored in a raw file beside it
    rois, truth = simulate_rois(None, 3, 1.0, 0.5, 0.0, 1e4, background=1.0, rng=1, roi=7,
                                oversampling=3)
    good = tmp_path / "rois.h5"
    write_rois(good, rois, truth, OpticalSystem(), "exact", {})
    read_rois(good)
    (tmp_path / "r").mkdir()
    for label, path in _external_variants(tmp_path / "r", rois, "rois"):
        with pytest.raises(InputError, match=label):
            read_rois(path)
    # a camera map in HDF5 that is virtual
    (tmp_path / "c").mkdir()
    for label, path in _external_variants(tmp_path / "c", np.full(SHAPE, 4.0), "variance"):
        cam = tmp_path / "c" / f"{path.stem}.toml"
        cam.write_text(f'[camera]\nvariance = "{path.name}"\n')
        with pytest.raises(InputError, match=label):
            Camera.from_toml(cam).maps(SHAPE)


# -- row 9: external data only when asked for, fingerprinted for --resume -----------------
def test_external_movie_data_is_read_when_allowed_and_resume_sees_it_change(
        scene, tmp_path, capsys, monkeypatch):
    """--allow-external-data reads a movie behind an external link exactly as the file
    itself; its source is part of the run's identity, so a --resume after the linked data
    changed is refused instead of mixing frames. Sources that are missing or not regular
    files (/dev/zero: endless data) are refused even when allowed."""
    import psflut.localize.run as loc

    d, movie, _, table = scene
    src = tmp_path / "source.h5"
    with h5py.File(src, "w") as f:
        f["movie"] = movie.astype(np.float32)
    link = tmp_path / "link.h5"
    with h5py.File(link, "w") as f:
        f["movie"] = h5py.ExternalLink(src.name, "movie")  # relative: beside the file
    assert open_movie(link, allow_external=True).sources == [src]
    (tmp_path / "cam.toml").write_text("[camera]\nbaseline = 0.0\n")  # photons, said so
    argv = ["--table", str(table), "--theta", "1", "--phi", "0.5", "--chunk-frames", "1",
            "--camera", str(tmp_path / "cam.toml")]
    assert main(["localize", str(src), *argv, "-o", str(tmp_path / "own.h5")]) == 0
    assert main(["localize", str(link), *argv, "--allow-external-data",
                 "-o", str(tmp_path / "linked.h5")]) == 0
    own, linked = (read_localizations(tmp_path / n)[0] for n in ("own.h5", "linked.h5"))
    for k in own:
        np.testing.assert_array_equal(own[k], linked[k])
    # interrupted after the first chunk (as Ctrl-C would), then the source changes
    real = loc.write_part
    calls = []

    def write_then_stop(*args, **kwargs):
        calls.append(1)
        if len(calls) > 1:
            raise KeyboardInterrupt
        real(*args, **kwargs)
    monkeypatch.setattr(loc, "write_part", write_then_stop)
    out = tmp_path / "resumed.h5"
    run = ["localize", str(link), *argv, "--allow-external-data", "-o", str(out)]
    assert main(run) == 130
    monkeypatch.setattr(loc, "write_part", real)
    capsys.readouterr()
    with h5py.File(src, "r+") as f:
        f["movie"][...] = movie[::-1].astype(np.float32)
    _one_line(capsys, [*run, "--resume"], "other inputs or settings")
    with h5py.File(src, "r+") as f:  # back as it was: the run continues
        f["movie"][...] = movie.astype(np.float32)
    os.utime(src, ns=(0, 0))  # and its fingerprint still differs (time): refused again
    _one_line(capsys, [*run, "--resume"], "other inputs or settings")
    # sources that are not data even when allowed
    zero = tmp_path / "zero.h5"
    with h5py.File(zero, "w") as f:
        f.create_dataset("movie", shape=(4, *SHAPE), dtype=np.float32,
                         external=[("/dev/zero", 0, h5py.h5f.UNLIMITED)])
    for label, path in _external_variants(tmp_path, movie.astype(np.float32), "movie")[2:]:
        with pytest.raises(InputError, match="missing"):
            open_movie(path, allow_external=True)
    with pytest.raises(InputError, match="/dev/zero, which is not a regular file"):
        open_movie(zero, allow_external=True)
    # sources that exist but do not hold the data (it would read as zeros or fill values)
    (tmp_path / "short.bin").write_bytes(bytes(100))
    with h5py.File(tmp_path / "short.h5", "w") as f:
        f.create_dataset("movie", shape=(4, *SHAPE), dtype=np.float32,
                         external=[(str(tmp_path / "short.bin"), 0, h5py.h5f.UNLIMITED)])
    with pytest.raises(InputError, match="external storage of 100 bytes for a dataset of 25600"):
        open_movie(tmp_path / "short.h5", allow_external=True)
    h5py.File(tmp_path / "empty.h5", "w").close()
    layout = h5py.VirtualLayout(shape=(4, *SHAPE), dtype=np.float32)
    layout[...] = h5py.VirtualSource(str(tmp_path / "empty.h5"), "movie", shape=(4, *SHAPE))
    with h5py.File(tmp_path / "hollow.h5", "w") as f:
        f.create_virtual_dataset("movie", layout, fillvalue=0)
    with pytest.raises(InputError, match="has no 'movie'"):
        open_movie(tmp_path / "hollow.h5", allow_external=True)
    with h5py.File(tmp_path / "nested.h5", "w") as f:  # one level only
        f["movie"] = h5py.ExternalLink("hollow.h5", "movie")
    with pytest.raises(InputError, match="is virtual"):
        open_movie(tmp_path / "nested.h5", allow_external=True)


def test_multi_file_ome_tiffs_are_refused_unless_allowed(tmp_path):
    """A multi-file OME-TIFF names other files for some frames: refused by default (it
    gave an IndexError) without opening them, read whole when allowed, refused when one
    of its files is gone or is not a regular file."""
    import uuid

    ids = [f"urn:uuid:{uuid.UUID(int=k)}" for k in (1, 2)]
    data = np.random.default_rng(5).integers(0, 100, (4, 32, 32)).astype(np.uint16)
    for k, name in enumerate(("a.ome.tif", "b.ome.tif")):
        xml = (f'<?xml version="1.0" encoding="UTF-8"?><OME xmlns="http://www.openmicroscopy'
               f'.org/Schemas/OME/2016-06" UUID="{ids[k]}"><Image ID="Image:0"><Pixels '
               'ID="Pixels:0" DimensionOrder="XYZCT" Type="uint16" SizeX="32" SizeY="32" '
               'SizeZ="1" SizeC="1" SizeT="4"><Channel ID="Channel:0" SamplesPerPixel="1"/>'
               f'<TiffData FirstT="0" IFD="0" PlaneCount="2"><UUID FileName="a.ome.tif">'
               f'{ids[0]}</UUID></TiffData><TiffData FirstT="2" IFD="0" PlaneCount="2"><UUID '
               f'FileName="b.ome.tif">{ids[1]}</UUID></TiffData></Pixels></Image></OME>')
        tifffile.imwrite(tmp_path / name, data[2 * k:2 * k + 2], description=xml,
                         metadata=None)
    a = tmp_path / "a.ome.tif"
    with pytest.raises(InputError, match="multi-file OME-TIFF .frames also in b.ome.tif"):
        open_movie(a)
    movie = open_movie(a, allow_external=True)
    assert movie.sources == [tmp_path / "b.ome.tif"]
    np.testing.assert_array_equal(movie.read(0, 4), data)
    np.testing.assert_array_equal(movie.read(1, 3), data[1:3])
    (tmp_path / "b.ome.tif").unlink()
    with pytest.raises(InputError, match="names b.ome.tif, which is missing"):
        open_movie(a, allow_external=True)
    os.mkfifo(tmp_path / "b.ome.tif")  # never opened: it would block for ever
    for allow in (False, True):
        with pytest.raises(InputError, match="multi-file|not a regular file"):
            open_movie(a, allow_external=allow)


# -- rows 15, 16: a full disk ------------------------------------------------------------
def _full_disk(monkeypatch, pattern):
    """os.fsync fails with ENOSPC for files whose name contains ``pattern`` (as a full
    disk reports it when the data reach the device)."""
    import errno

    real = os.fsync

    def fsync(fd):
        if pattern in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd)
    monkeypatch.setattr(os, "fsync", fsync)


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc (Linux)")
@pytest.mark.parametrize("fails", ["table", "MANIFEST"])
def test_a_full_disk_while_building_a_table_leaves_nothing(tmp_path, capsys, monkeypatch,
                                                           fails):
    """The table and its MANIFEST line are written together: when either write fails,
    one line names the file and neither the table, nor a MANIFEST, nor a temporary file
    is left."""
    out = tmp_path / "t.h5"
    _full_disk(monkeypatch, ".t.h5." if fails == "table" else ".MANIFEST.")
    last = _last_line(capsys, ["build-tables", "default", "-o", str(out), "--validate-n", "0"])
    assert last.endswith(f"{tmp_path / ('t.h5' if fails == 'table' else 'MANIFEST')}: cannot "
                         "write: No space left on device"), last
    assert sorted(p.name for p in tmp_path.iterdir()) == ["MANIFEST.lock"] * (
        fails == "MANIFEST")


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc (Linux)")
def test_a_full_disk_while_localizing_keeps_only_finished_chunks(scene, tmp_path, capsys,
                                                                 monkeypatch):
    """No room for the first chunk: one line, nothing left. No room for the output: the
    finished chunks stay, the line says --resume, and --resume then writes the same
    localizations as an undisturbed run."""
    d, movie, _, table = scene
    np.save(tmp_path / "m.npy", movie)
    argv = ["localize", str(tmp_path / "m.npy"), "--table", str(table), "--theta", "1",
            "--phi", "0.5", "--chunk-frames", "1", "--format", "native,picasso"]
    assert main([*argv, "-o", str(tmp_path / "ref.h5")]) == 0
    capsys.readouterr()
    with monkeypatch.context() as m:
        _full_disk(m, ".chunk_")
        _last_line(capsys, [*argv, "-o", str(tmp_path / "a.h5")], "h5: cannot write: No "
                   "space left on device; nothing was kept")
    assert not list(tmp_path.glob("a*"))
    with monkeypatch.context() as m:
        _full_disk(m, ".b_locs.hdf5.")  # the Picasso file, after the native one
        _last_line(capsys, [*argv, "-o", str(tmp_path / "b.h5")], "b_locs.hdf5: cannot write",
                   "4 finished chunk(s) are kept", "--resume")
    assert sorted(p.name for p in tmp_path.glob("b*")) == ["b.h5.parts"]
    assert main([*argv, "-o", str(tmp_path / "b.h5"), "--resume"]) == 0
    ref, got = (read_localizations(tmp_path / n)[0] for n in ("ref.h5", "b.h5"))
    for k in ref:
        np.testing.assert_array_equal(ref[k], got[k])


# -- row 18: small files that declare a lot -----------------------------------------------
def test_small_files_declaring_much_data_are_refused_before_reading(default_table_file,
                                                                   tmp_path, capsys):
    """A 12 kB gzip HDF5 declaring 80,000 frames of 1024 x 1024 (168 GB of float16) and
    a 6 kB ROI file declaring 1.7 GB: refused with what they declare and the option that
    raises the limit; with the limit raised, the movie reaches the next check."""
    movie = tmp_path / "big.h5"
    with h5py.File(movie, "w") as f:
        f.create_dataset("movie", shape=(80_000, 1024, 1024), dtype=np.float16,
                         chunks=(1, 1024, 1024), compression="gzip")
        f["movie"][0] = 1.0  # one stored chunk: the file stays tiny
    assert movie.stat().st_size < 20_000
    with pytest.raises(InputError, match="declares 80000 frames of 1024 x 1024 float16 "
                       r"\(168 GB\).*--max-expansion"):
        open_movie(movie)
    assert open_movie(movie, max_expansion=1e9).n_frames == 80_000
    rois = tmp_path / "rois.h5"
    with h5py.File(rois, "w") as f:
        f.attrs["format"], f.attrs["format_version"] = "psflut-rois", 1
        f.create_dataset("rois", shape=(700_000, 17, 17), dtype=np.float64,
                         chunks=(1000, 17, 17), compression="gzip")
    assert rois.stat().st_size < 10_000
    err = _one_line(capsys, ["fit", str(rois), "--table", str(default_table_file), "--theta", "1",
                             "--phi", "0.5", "-o", str(tmp_path / "f.h5")],
                    "700000 ROIs of 17 x 17 px", "--max-expansion")
    assert "1.62 GB" in err, err


# -- rows 2, 3, 17, 19: implausible numbers ------------------------------------------------
@pytest.mark.parametrize("changes, match", [
    ({"wavelength_nm": 1e-3}, "wavelength_nm"), ({"pixel_size_nm": 1e6}, "pixel_size_nm"),
    ({"z_dipole_nm": 1e300}, "z_dipole_nm"), ({"zernike": {5: 1e300}}, r"zernike\[5\]"),
    ({"zernike": {5000: 0.1}}, "Noll index 5000"), ({"zernike": {10**9: 0.1}}, "Noll index"),
    ({"n_immersion": 40.0, "na": 1.0}, "n_immersion"),
])
def test_implausible_optics_are_refused(changes, match):
    with pytest.raises(ConfigError, match=match):
        OpticalSystem(**changes)


@pytest.mark.parametrize("changes, match", [
    ({"emitter_max_px": 1e300}, "emitter_max_px"), ({"theta_step_deg": 1e-300}, "theta_step"),
    ({"defocus_min_nm": -1e300}, "defocus_min_nm"), ({"defocus_step_nm": 1e-9}, "defocus_step"),
])
def test_implausible_tables_are_refused(changes, match):
    with pytest.raises(ConfigError, match=match):
        TableConfig(**changes)


def test_implausible_recipe_file_is_one_line(tmp_path, capsys):
    p = tmp_path / "r.toml"
    p.write_text("[table]\nemitter_max_px = 1e300\n")
    _one_line(capsys, ["build-tables", str(p)], str(p), "emitter_max_px")


def test_zernike_polynomials_up_to_the_bound_are_exact():
    """Every Noll index up to MAX_NOLL against exact rational arithmetic (the same
    formula in fractions): relative to the polynomial's largest value, within 1e-12."""
    rho = [Fraction(k, 16) for k in range(17)]
    for j in range(2, MAX_NOLL + 1):
        n, m = noll_to_nm(j)
        ma = abs(m)
        exact = []
        for r in rho:
            total = Fraction(0)
            for s in range((n - ma) // 2 + 1):
                num = (-1) ** s * _fact(n - s)
                den = _fact(s) * _fact((n + ma) // 2 - s) * _fact((n - ma) // 2 - s)
                total += Fraction(num, den) * r ** (n - 2 * s)
            exact.append(float(total))
        # at an azimuth where the angular factor is 1 (cos 0, sin π/2)
        azimuth = np.full(len(rho), np.pi / (2 * ma) if m < 0 else 0.0)
        got = zernike_noll(j, np.array([float(r) for r in rho]), azimuth)
        norm = np.sqrt(n + 1) if m == 0 else np.sqrt(2 * (n + 1))
        ref = norm * np.array(exact)
        assert np.abs(got - ref).max() <= 1e-12 * np.abs(ref).max(), j


def _fact(k):
    out = 1
    for i in range(2, k + 1):
        out *= i
    return out


@pytest.mark.parametrize("line, match", [
    ("sensitivity = 1e-300", "sensitivity"), ("baseline = 1e308", "baseline"),
    ("em_gain = 1e300", "em_gain"),
])
def test_implausible_camera_numbers_are_refused(tmp_path, line, match):
    p = tmp_path / "cam.toml"
    p.write_text(f"[camera]\n{line}\n")
    with pytest.raises(ConfigError, match=match):
        Camera.from_toml(p)


def test_implausible_camera_maps_are_refused(tmp_path):
    with pytest.raises(InputError, match="adu_per_photon"):
        CameraMaps(np.zeros(SHAPE), np.full(SHAPE, 1e-300), np.ones(SHAPE))
    with pytest.raises(InputError, match="variance_adu2"):
        CameraMaps(np.zeros(SHAPE), np.ones(SHAPE), np.full(SHAPE, 1e300))
    np.save(tmp_path / "gain.npy", np.full(SHAPE, 1e-300))
    (tmp_path / "cam.toml").write_text('[camera]\nadu_per_electron = "gain.npy"\n')
    with pytest.raises(InputError, match="adu_per_photon"):
        Camera.from_toml(tmp_path / "cam.toml").maps(SHAPE)


# -- row 14: two runs on one output --------------------------------------------------------
def test_a_second_run_on_the_same_output_is_refused_while_the_first_writes(scene, tmp_path,
                                                                           capsys):
    """The run holds a lock on its parts folder; another run (or --resume) meanwhile gets
    one line naming the output, and the first run's parts are untouched."""
    import fcntl

    d, movie, _, table = scene
    np.save(tmp_path / "m.npy", movie)
    (tmp_path / "cam.toml").write_text("[camera]\nbaseline = 0.0\n")  # photons, said so
    out = tmp_path / "locs.h5"
    parts = tmp_path / "locs.h5.parts"
    parts.mkdir()
    (parts / "chunk_000000.h5").write_bytes(b"in progress")
    fd = os.open(parts, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)  # as a running localize holds it
    argv = ["localize", str(tmp_path / "m.npy"), "--table", str(table), "--theta", "1",
            "--phi", "0.5", "--camera", str(tmp_path / "cam.toml"), "-o", str(out)]
    try:
        for extra in ([], ["--resume"], ["--overwrite"]):
            _one_line(capsys, [*argv, *extra], str(out), "another psflut localize run")
        assert (parts / "chunk_000000.h5").read_bytes() == b"in progress"
    finally:
        os.close(fd)
    assert main([*argv, "--overwrite"]) == 0 and out.exists() and not parts.exists()


# -- row 18: declared sizes --------------------------------------------------------------
def test_a_tiny_file_declaring_huge_frames_is_refused_before_any_work(default_table_file,
                                                                      tmp_path, capsys):
    """1.4 kB of gzip HDF5 declaring 400 frames of 16384 x 16384 px: refused with the
    memory a chunk would need and the --chunk-frames that fits, nothing allocated."""
    p = tmp_path / "huge.h5"
    with h5py.File(p, "w") as f:
        f.create_dataset("movie", shape=(400, 16384, 16384), dtype=np.uint16,
                         chunks=(1, 256, 256), compression="gzip")
    assert p.stat().st_size < 100_000
    argv = ["localize", str(p), "--table", str(default_table_file), "--theta", "1",
            "--phi", "0.5", "-o", str(tmp_path / "l.h5")]
    _one_line(capsys, argv, "400 frames of 16384 x 16384 uint16", "--max-expansion")
    err = _one_line(capsys, [*argv, "--max-expansion", "1e9"], "GiB", "--chunk-frames 8 ")
    assert "400 frames" not in err  # the chunk (200 frames), not the movie
    assert not list(tmp_path.glob("l.h5*"))


# -- smaller: OME pixel-size units ---------------------------------------------------------
@pytest.mark.parametrize("unit, nm", [("nm", 108.0), ("&#181;m", 108e3), ("µm", 108e3),
                                      ("μm", 108e3), ("pm", 0.108), ("Å", 10.8)])
def test_ome_pixel_sizes_in_any_length_unit_are_checked(unit, nm):
    from psflut.movie import _ome_pixel_nm

    xml = f'<Pixels PhysicalSizeX="108" PhysicalSizeXUnit="{unit}" />'
    assert _ome_pixel_nm(xml) == pytest.approx(nm)
    with pytest.raises(InputError, match="not a length unit"):
        _ome_pixel_nm('<Pixels PhysicalSizeX="1" PhysicalSizeXUnit="in" />', "m.ome.tif")


# -- enumerations: integers that are labels --------------------------------------------
def test_hdf5_enumerations_are_not_read_as_numbers(tmp_path):
    """h5py shows an enum dataset as integers; its values are labels, not ADU or photons:
    refused for movies, ROI files and camera maps."""
    enum = h5py.enum_dtype({"dark": 0, "bright": 1}, basetype="u1")
    with h5py.File(tmp_path / "m.h5", "w") as f:
        f.create_dataset("movie", data=np.ones((2, *SHAPE), np.uint8), dtype=enum)
    with pytest.raises(InputError, match="movie data must be numbers, got an enumeration"):
        open_movie(tmp_path / "m.h5")
    with h5py.File(tmp_path / "r.h5", "w") as f:
        f.attrs["format"], f.attrs["format_version"] = "psflut-rois", 1
        f.create_dataset("rois", data=np.ones((2, 7, 7), np.uint8), dtype=enum)
    with pytest.raises(InputError, match="must be numbers"):
        read_rois(tmp_path / "r.h5")
    with h5py.File(tmp_path / "c.h5", "w") as f:
        f.create_dataset("variance", data=np.ones(SHAPE, np.uint8), dtype=enum)
    (tmp_path / "cam.toml").write_text('[camera]\nvariance = "c.h5"\n')
    with pytest.raises(InputError, match="enumeration"):
        Camera.from_toml(tmp_path / "cam.toml").maps(SHAPE)
