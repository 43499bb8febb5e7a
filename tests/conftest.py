import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
# Tables built on demand (built-in recipe names) go to a cache folder of this session's,
# never to the user's: set before psflut reads it, inherited by the commands tests run.
os.environ["PSFLUT_CACHE"] = tempfile.mkdtemp(prefix="psflut-test-cache-")

from psflut import DirectPSF, OpticalSystem  # noqa: E402


@pytest.fixture(scope="session")
def model():
    """The paper's system (Z6 = 0.7 rad), exact axial term."""
    return DirectPSF(OpticalSystem())


@pytest.fixture(scope="session")
def model_noab():
    """No aberrations, otherwise the defaults."""
    return DirectPSF(OpticalSystem(zernike={}))


@pytest.fixture(scope="session")
def default_table_file(tmp_path_factory):
    """The default recipe's table, validated at 500 configurations, saved once per session."""
    from psflut import build_table

    table = build_table(progress=False)
    table.validate(n=500, seed=0)
    return table.save(tmp_path_factory.mktemp("default") / "paper-na07-astig75.h5")


@pytest.fixture(scope="session")
def default_cache(default_table_file):
    """The user cache folder holding the default table, where ``--table default`` and
    ``open_table("default")`` find it (a copy of :func:`default_table_file`)."""
    from psflut.table import cached_table_path

    path = cached_table_path("default")
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        shutil.copy(default_table_file, path)
    return path


@pytest.fixture(scope="session", autouse=True)
def _session_cache_removed():
    """The session's cache folder goes when the session ends."""
    yield
    shutil.rmtree(os.environ["PSFLUT_CACHE"], ignore_errors=True)
