"""Movie readers: TIFF (memory-mapped and compressed), .npy and HDF5 read the same frames;
unreadable files fail with one line."""

import h5py
import numpy as np
import pytest
import tifffile

from psflut import InputError
from psflut.movie import open_movie


def test_movie_formats_read_the_same_frames(tmp_path):
    rng = np.random.default_rng(3)
    data = rng.integers(0, 4000, (7, 20, 24)).astype(np.uint16)
    tifffile.imwrite(tmp_path / "m.tif", data)
    tifffile.imwrite(tmp_path / "c.tif", data, compression="zlib")  # not memory-mappable
    np.save(tmp_path / "m.npy", data)
    with h5py.File(tmp_path / "m.h5", "w") as f:
        f["movie"] = data
    for name in ("m.tif", "c.tif", "m.npy", "m.h5"):
        mv = open_movie(tmp_path / name)
        assert mv.n_frames == 7 and mv.shape == (20, 24), name
        assert np.array_equal(mv.read(2, 5), data[2:5].astype(float)), name
    with pytest.raises(InputError, match="not found"):
        open_movie(tmp_path / "nope.tif")
    (tmp_path / "x.txt").write_text("no")
    with pytest.raises(InputError, match="unknown movie format"):
        open_movie(tmp_path / "x.txt")
    (tmp_path / "broken.tif").write_bytes(b"II*\x00garbage")
    with pytest.raises(InputError, match="broken.tif"):
        open_movie(tmp_path / "broken.tif")
