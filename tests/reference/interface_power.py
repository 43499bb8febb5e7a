"""Power a dipole radiates into the lower medium of a single interface, by 1-D quadrature.

The closed-form angular distributions of Lukosz & Kunz (JOSA 67, 1607, 1977) in the form
of Hellen & Axelrod (JOSA B 4, 337, 1987): a dipole in medium 1 (index n1) at height z
above a planar interface with medium 3 (n3 > n1), its far field in medium 3 at angle θ3.
With cos θ1 = √(1 − (n3 sin θ3 / n1)²) (imaginary beyond the critical angle), per unit
solid angle and up to one constant,

    perpendicular (z) dipole:  cos²θ3 · 4 n3² sin²θ3 / |n3 cos θ1 + n1 cos θ3|²
    parallel dipole, averaged over azimuth:
                               cos²θ3 · 2 n1² (1 / |n1 cos θ1 + n3 cos θ3|²
                                               + |cos θ1|² / |n3 cos θ1 + n1 cos θ3|²)

each times exp(−2 k0 z √(n3² sin²θ3 − n1²)) beyond the critical angle. These are written
from the plane-wave (Weyl) expansion and the Fresnel coefficients of one interface,
sharing no code with psflut. ``power`` integrates them over the pupil, in the pupil
measure d(sin θ3 cos Φ) d(sin θ3 sin Φ) = cos θ3 sin θ3 dθ3 dΦ used by a uniformly
sampled back focal plane with the aplanatic √cos θ3 (one cos θ3 fewer than per solid
angle), so the result equals Σ|E_pupil|² over the pupil times the sample area.
"""

import cmath
import math

from scipy.integrate import quad


def _densities(theta3, n1, n3, k0, z_nm):
    s3, c3 = math.sin(theta3), math.cos(theta3)
    c1 = cmath.sqrt(1 - (n3 * s3 / n1) ** 2)
    decay = math.exp(-2 * k0 * z_nm * math.sqrt(max(0.0, (n3 * s3) ** 2 - n1 ** 2)))
    perp = 4 * n3 ** 2 * s3 ** 2 / abs(n3 * c1 + n1 * c3) ** 2
    par = 2 * n1 ** 2 * (1 / abs(n1 * c1 + n3 * c3) ** 2
                         + abs(c1) ** 2 / abs(n3 * c1 + n1 * c3) ** 2)
    # per solid angle: cos²θ3 · (…); in the pupil measure one cos θ3 fewer.
    return par * c3 * decay, perp * c3 * decay


def power(na, n1, n3, wavelength_nm, z_nm=0.0):
    """Power into medium 3 within ``na`` for a parallel and a perpendicular dipole.

    Returns
    -------
    dict with keys ``("parallel", "perpendicular")`` of (below, above) pairs: the power
    collected below and above the critical angle asin(n1/n3).
    """
    k0 = 2 * math.pi / wavelength_nm
    t_max = math.asin(na / n3)
    t_crit = math.asin(min(1.0, n1 / n3))
    out = {}
    for index, name in enumerate(("parallel", "perpendicular")):
        def f(t):
            return _densities(t, n1, n3, k0, z_nm)[index] * math.sin(t) * math.cos(t) * 2 * math.pi
        below = quad(f, 0.0, min(t_crit, t_max), limit=200, epsabs=0, epsrel=1e-12)[0]
        above = (quad(f, t_crit, t_max, limit=200, epsabs=0, epsrel=1e-12)[0]
                 if t_max > t_crit else 0.0)
        out[name] = (below, above)
    return out
