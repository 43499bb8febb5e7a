"""Tolerances in one place, each with its reason (style.md habit 8)."""

#: Matrix DFT vs explicit quadrature: same sums in another order; float64 round-off.
TWIN_REL = 1e-10
#: Basis reconstruction is algebraically exact (docs/physics.md §7.6).
BASIS_REL = 1e-10
#: Homogeneous-medium power ratio (§7.1). The discrete circular pupil's edge error falls
#: as N^-2: measured 2.3e-3 at 129 samples, 5.4e-4 at 257, so the check runs at 257.
HOMOGENEOUS_REL = 1e-3
HOMOGENEOUS_PUPIL_SAMPLES = 257
#: Exact derivatives vs central differences (§7.5); measured <= 1e-8 at these steps.
DERIV_REL = 1e-4
#: Airy encircled energy of an equal-area circle vs the square ROI (§7.2): "about 1 %";
#: a square is not a circle and the dipole not a scalar point: measured 1.15 % at R = 17.
AIRY_ABS = 0.015
#: Integer-pixel translation (§7.4) is exact up to round-off in the DFT phases.
SHIFT_REL = 1e-10
#: Monte-Carlo: bias within 3 standard errors, sigma/CRB within the acceptance window.
BIAS_SIGMAS = 3.0
SIGMA_OVER_CRB = (0.85, 1.2)
#: Fitting with q = 3 against data simulated at q = 9 shifts d by ~0.2 nm (measured:
#: 0.33 nm at q = 3, 0.12 nm at q = 9 on the same 200 ROIs), the paper's Fig. S1 effect.
Q3_DEFOCUS_BIAS_NM = 0.3
#: The same q = 3 mismatch biases the fitted photon count: measured -0.11 % of N at
#: q = 3 and -0.02 % at q = 9 on the same 100 ROIs (b = 100, N = 5e5).
Q3_PHOTON_BIAS_REL = 0.002
#: Spline kernel vs the explicit-basis twin: same sums in another order (float64).
TWIN_SPLINE_REL = 1e-12
#: Cubic polynomials are reproduced exactly by cubic B-splines; float64 round-off.
CUBIC_REL = 1e-10
#: The table stores float32 coefficients: values at nodes carry ~6e-8 relative rounding
#: of coefficients of both signs that sum to the value; 1e-6 of the peak bounds it.
TABLE_FLOAT32_REL = 1e-6
#: Integer-pixel shifts reuse the same nodes; only the float64 fraction differs.
SHIFT_TABLE_REL = 1e-9
#: Table vs direct on test-size tables (s = 4, Δd = 25 nm): the validation target, 1e-3 of the peak
#: (measured 7e-6 at s = 4), 1e-2 for derivatives and 1 % for CRBs.
TABLE_VALUE_REL = 1e-3
TABLE_DERIV_REL = 1e-2
TABLE_CRB_REL = 1e-2
#: "Table >= -(tiny)": the pixel-integrated PSF is > 9e-4 of the peak in a 9 px ROI and the
#: interpolation error < 1e-5, so any negative value beyond 1e-6 of the peak is a defect.
NONNEG_REL = 1e-6
#: Supercritical power against the 1-D Lukosz–Kunz quadrature (tests/reference/
#: interface_power.py). The pupil grid bins each sample whole on one side of the critical
#: circle, an O(1/N) error in the split: measured <= 1.6e-3 at the default 385 samples and
#: <= 2.3e-4 at 1025; the totals (no split) <= 2.1e-4 and <= 1.3e-4.
SUPERCRITICAL_SPLIT_REL = {385: 2e-3, 1025: 5e-4}
SUPERCRITICAL_TOTAL_REL = 5e-4
