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
