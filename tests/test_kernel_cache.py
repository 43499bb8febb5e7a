"""numba's on-disk cache follows the sources of every kernel module, not only the
caller's file: editing a callee in another kernel file recompiles its cached callers."""

import shutil
import subprocess
import sys
from pathlib import Path

from psflut._kernels import _cache, mle, spline, weights

ROOT = Path(__file__).resolve().parents[1]

CALLEE = "from numba import njit\nfrom ._flags import JIT\n\n\n@njit(**JIT)\ndef g(x):\n" \
         "    return {body}\n"
CALLER = "from numba import njit\nfrom ._flags import JIT\nfrom .callee import g\n\n\n" \
         "@njit(**JIT)\ndef f(x):\n    return g(x) + 1.0\n"
RUN = "from psflut._kernels.caller import f; print(f(2.0))"


def test_every_kernel_uses_the_source_digest_cache():
    assert _cache.CACHE
    for fn in (mle.fit_batch, mle.fit_one, spline.roi_eval, spline.roi_eval_batch,
               weights.basis_bank_weights):
        assert type(fn._cache._impl._locator).__module__ == _cache.__name__, fn


def test_editing_a_callee_recompiles_a_cached_caller(tmp_path):
    pkg = tmp_path / "psflut"
    shutil.copytree(ROOT / "psflut", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    (pkg / "_kernels" / "caller.py").write_text(CALLER)
    callee = pkg / "_kernels" / "callee.py"

    def run():
        out = subprocess.run([sys.executable, "-c", RUN], cwd=tmp_path, capture_output=True,
                             text=True, timeout=300, env={"PYTHONPATH": str(tmp_path),
                                                          "PATH": "/usr/bin:/bin"})
        assert out.returncode == 0, out.stderr
        return float(out.stdout)

    callee.write_text(CALLEE.format(body="x * 10.0"))
    assert run() == 21.0
    assert list((pkg / "_kernels" / "__pycache__").glob("caller.f-*.nbi"))  # it is cached
    assert run() == 21.0  # from the cache
    callee.write_text(CALLEE.format(body="x * 100.0"))  # the caller's file is unchanged
    assert run() == 201.0
