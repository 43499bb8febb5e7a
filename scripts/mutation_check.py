#!/usr/bin/env python
"""Mutation check: do the tests catch small, plausible mistakes?

Each mutation (a sign flip, a 5 % scale, a wrong power) is applied to a fresh copy of the
package in a temporary folder, and the tests that ought to notice are run against it.
A mutation the tests do not notice ("SURVIVED") is a hole in the suite. Prints a table
and exits 1 if any mutation survived. Takes ~1–2 minutes per mutation (the copy's
kernels compile afresh); ``--only 1,4`` runs a subset.
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (what, file, text, mutated text, tests that must fail)
MUTATIONS = [
    ("fit_rois log-likelihood x 1.05", "psflut/fit.py",
     "loglik=np.where(bad, 0.0, info[:, mle.INFO_LOGLIK]),",
     "loglik=np.where(bad, 0.0, 1.05 * info[:, mle.INFO_LOGLIK]),",
     ["tests/test_fit_exact.py"]),
    ("camera read noise var/gain instead of var/gain²", "psflut/camera.py",
     "return self.variance_adu2 / self.adu_per_photon ** 2",
     "return self.variance_adu2 / self.adu_per_photon",
     ["tests/test_camera.py", "tests/test_fit_exact.py"]),
    ("estimate_background x 1.05", "psflut/fit.py",
     "    return rim.mean(axis=1)", "    return 1.05 * rim.mean(axis=1)",
     ["tests/test_fit_exact.py"]),
    ("sign of the quotient rule of the ROI-normalised model (kernel)",
     "psflut/_kernels/mle.py",
     "dpsf[k, i, j] = dpsf[k, i, j] / total - psf[i, j] * dsum / total",
     "dpsf[k, i, j] = dpsf[k, i, j] / total + psf[i, j] * dsum / total",
     ["tests/test_fit_exact.py"]),
    ("fitted CRB x 1.05 (kernel)", "psflut/_kernels/mle.py",
     "crb_out[idx[r]] = s.sd[r]", "crb_out[idx[r]] = 1.05 * s.sd[r]",
     ["tests/test_fit_exact.py"]),
    ("Fisher information weights 1/μ x 1.05 (crb)", "psflut/crb.py",
     "w = 1.0 / mu.reshape(n, -1)", "w = 1.05 / mu.reshape(n, -1)",
     ["tests/test_fit_exact.py"]),
    ("B-spline weight of the fourth node / 6.3", "psflut/_kernels/spline.py",
     "w[3] = f3 / 6.0", "w[3] = f3 / 6.3",
     ["tests/test_table.py::test_kernel_matches_explicit_basis_twin"]),
    ("sign of the defocus phase", "psflut/pupil.py",
     "optics.k0_per_nm * optics.n_immersion * (cos3 - mean)",
     "-optics.k0_per_nm * optics.n_immersion * (cos3 - mean)", ["tests/test_direct.py"]),
    ("kernel deviance x 0.95", "psflut/_kernels/mle.py",
     "dev += 2.0 * (", "dev += 1.9 * (", ["tests/test_gof.py"]),
    ("ADU to photons x 1.05", "psflut/camera.py",
     "return (np.asarray(adu, float) - self.offset_adu) / self.adu_per_photon",
     "return 1.05 * (np.asarray(adu, float) - self.offset_adu) / self.adu_per_photon",
     ["tests/test_camera.py"]),
    ("image-plane normalisation x 1.05", "psflut/direct.py",
     "self._scale = (p * self.grid.dk_per_nm / (2 * math.pi)) ** 2 / n_in",
     "self._scale = 1.05 * (p * self.grid.dk_per_nm / (2 * math.pi)) ** 2 / n_in",
     ["tests/test_direct.py"]),
    ("sign of the fitted offset in the movie position", "psflut/localize/chunk.py",
     'x_px = spots["cols"] + res.x_nm / pix', 'x_px = spots["cols"] - res.x_nm / pix',
     ["tests/test_localize.py::test_end_to_end_recall_jaccard_and_rmse_at_the_crb"]),
    ("simulated background x 1.05", "psflut/simulate.py",
     "    bg = background\n", "    bg = 1.05 * background\n", ["tests/test_simulate.py"]),
    ("p-values ignore the fitted parameters (deviance mean and variance uncorrected)",
     "psflut/gof.py",
     "m = np.maximum(np.asarray(mean, float) - n_params, 1e-12)\n"
     "    v = np.maximum(np.asarray(var, float) - 2.0 * n_params, 1e-12)",
     "m = np.maximum(np.asarray(mean, float) - 0, 1e-12)\n"
     "    v = np.maximum(np.asarray(var, float) - 0, 1e-12)",
     ["tests/test_gof.py::test_p_values_count_the_fitted_parameters"]),
    ("held members' light left out of a group's model", "psflut/_kernels/group.py",
     "vm[where[t]] = batch.v[off + t] + mu[where[t]]", "vm[where[t]] = batch.v[off + t]",
     ["tests/test_groups.py::test_noise_free_data_give_the_truth_and_a_held_neighbour_is_needed"]),
    ("group Fisher information weights 1/μ x 1.05 (kernel)", "psflut/_kernels/group.py",
     "acc += jac[a, t] * jac[b, t] / mu[t]", "acc += 1.05 * jac[a, t] * jac[b, t] / mu[t]",
     ["tests/test_groups.py::"
      "test_two_overlapping_emitters_agree_with_the_direct_models_joint_fit"]),
    ("orientations never matched again after the joint fits", "psflut/localize/chunk.py",
     "        rematch = (None if orient is None",
     "        rematch = None and (None if orient is None",
     ["tests/test_crowded.py::test_close_pairs_are_fitted_together_and_a_missed_one_is_added"]),
]


def copy_tree(dest):
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                           cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for rel in files:
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def run(index, what, rel, old, new, tests):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        copy_tree(tmp)
        path = tmp / rel
        text = path.read_text()
        if text.count(old) != 1:
            return "NOT APPLIED", f"{old!r} found {text.count(old)} times in {rel}"
        path.write_text(text.replace(old, new))
        env = dict(os.environ, PYTHONPATH=str(tmp))
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q",
                              "-p", "no:cacheprovider", *tests], cwd=tmp, env=env,
                             capture_output=True, text=True)
        seconds = time.perf_counter() - t0
        failed = [ln.split(" ")[1] for ln in res.stdout.splitlines()
                  if ln.startswith("FAILED ")]
        if res.returncode == 0:
            return "SURVIVED", f"{seconds:.0f} s"
        if res.returncode != 1 or not failed:  # not a test failure: no verdict
            return "ERROR", (res.stdout + res.stderr).strip().splitlines()[-1]
        return "killed", f"{failed[0]} ({seconds:.0f} s)"


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", help="comma-separated mutation numbers (1-based)")
    args = ap.parse_args()
    pick = ({int(k) for k in args.only.split(",")} if args.only
            else set(range(1, len(MUTATIONS) + 1)))
    print("| # | mutation | outcome | caught by |\n|---|---|---|---|", flush=True)
    survived = 0
    for i, m in enumerate(MUTATIONS, start=1):
        if i not in pick:
            continue
        outcome, detail = run(i, *m)
        survived += outcome != "killed"
        print(f"| {i} | {m[0]} | {outcome} | {detail} |", flush=True)
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
