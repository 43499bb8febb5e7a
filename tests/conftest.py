import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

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
