"""A TIRF-class objective end to end: resolution chosen from the optics, a table that
passes validation against the direct model, fits of direct-model ROIs at the CRB."""

import math

import numpy as np
import pytest

from psflut import DirectPSF, build_table
from psflut.fit import fit_rois
from psflut.recipe import Recipe, choose_resolution
from psflut.simulate import simulate_rois
from psflut.status import FitStatus
from tolerances import BIAS_SIGMAS

# The built-in TIRF recipe, with a smaller ROI and defocus range so it builds in the suite.
RECIPE = Recipe.from_toml("tirf-na149-oil").replace_table(
    roi_max_px=13, emitter_max_px=1.5, defocus_min_nm=-200.0, defocus_max_nm=200.0)
PHI = 0.9
#: σ/CRB window of the issue (0.9–1.1): 400 fits estimate σ to ±3.5 % (1 s.e.).
SIGMA_WINDOW = (0.9, 1.1)


@pytest.fixture(scope="module")
def tirf():
    table = build_table(RECIPE, progress=False)
    return table, DirectPSF(RECIPE.optics)


def test_tirf_resolution_is_chosen_from_the_optics():
    assert RECIPE.optics.pupil_samples == 385
    assert (RECIPE.table.nodes_per_px, RECIPE.table.subsamples_per_node,
            RECIPE.table.defocus_step_nm) == (4, 6, 10.0)
    assert choose_resolution(Recipe().optics) == {
        "nodes_per_px": 2, "subsamples_per_node": 6, "defocus_step_nm": 50.0}


def test_table_matches_direct_model_at_na_149(tirf):
    table, _ = tirf
    report = table.validate(n=60, seed=3)
    assert report["passed"], table.validation_summary()
    assert report["value_max_rel"] <= 1e-3


@pytest.mark.parametrize("theta, d", [(math.pi / 2, -100.0), (0.6, 60.0)])
def test_fits_reach_the_crb_at_na_149(tirf, theta, d):
    table, model = tirf
    n = 400
    rois, truth = simulate_rois(RECIPE.optics, n, theta, PHI, d, 1e5, background=9.0, roi=13,
                                rng=11, model=model)
    res = fit_rois(table, rois, theta, PHI, params="xydNb")
    ok = res.status == FitStatus.CONVERGED
    assert ok.all(), res.status_counts()
    for key, true in (("x", truth.x_nm), ("y", truth.y_nm), ("d", truth.d_nm)):
        err = getattr(res, f"{key}_nm")[ok] - true[ok]
        crb = np.median(res.crb[key][ok])
        assert abs(err.mean()) <= BIAS_SIGMAS * err.std() / math.sqrt(ok.sum()), key
        assert SIGMA_WINDOW[0] <= err.std() / crb <= SIGMA_WINDOW[1], (key, err.std() / crb)


def test_failed_validation_names_the_keys_and_values_that_pass():
    # NA 1.2 oil with one node per pixel (the rule chooses 3): too coarse.
    coarse = Recipe(RECIPE.optics.replace(na=1.2, zernike={}), RECIPE.table).replace_table(
        roi_max_px=9, emitter_max_px=0.5, defocus_min_nm=-50.0, defocus_max_nm=50.0,
        nodes_per_px=1, subsamples_per_node=12, defocus_step_nm=25.0)
    table = build_table(coarse, progress=False)
    table.validate(n=30, seed=2)
    summary = table.validation_summary()
    assert "FAILED" in summary
    hints = table.resolution_hints()
    assert len(hints) == 1 and "nodes_per_px = " in hints[0] and hints[0] in summary
    s = int(hints[0].split("nodes_per_px = ")[1].split()[0])
    q = int(hints[0].split("subsamples_per_node = ")[1].split()[0])
    fixed = build_table(coarse.replace_table(nodes_per_px=s, subsamples_per_node=q),
                        progress=False)
    assert fixed.validate(n=30, seed=2)["passed"], fixed.validation_summary()
