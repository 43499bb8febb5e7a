"""Table layouts: how a table's spline banks are built from the six dipole-basis images,
how an orientation becomes bank weights, and what the file stores besides coefficients.

A table evaluates ``PSF = Σ_b w_b(θ, φ) · S_b(u, v, d)`` with one kernel for every layout;
a :class:`Layout` supplies the banks ``S_b`` and the rule ``w_b(θ, φ)``. The two layouts:

``dipole-basis``
    Six banks B_xx … B_yz and the pupil-power matrix P (docs/physics.md §6): exact for
    every orientation, with closed-form θ, φ derivatives, so the orientation can be fitted.
``orientation-grid``
    One bank per node of a (θ, φ) grid, each the normalised PSF of that orientation;
    Catmull-Rom weights over the 4 × 4 nearest nodes.

To add a layout, subclass :class:`Layout`, implement its methods and add an instance to
:data:`LAYOUTS`; the recipe, the builder, the file reader and the fitter then use it.
"""

from __future__ import annotations

import math

import numpy as np
from tqdm import tqdm

from ._kernels import weights as _weights
from .errors import TableError
from .orientation import BASIS_NAMES

__all__ = ["Layout", "DipoleBasis", "OrientationGrid", "LAYOUTS", "get_layout"]


class Layout:
    """How a table's banks relate to orientations. Subclasses set :attr:`name`."""

    #: The recipe's ``layout`` value.
    name = ""
    #: The bank weights have exact θ, φ derivatives everywhere, so the validation checks
    #: the θ, φ derivatives and orientations can be fitted. The fit kernel then recomputes
    #: the weights at every step with the dipole-basis rule
    #: (``_kernels.weights.basis_bank_weights``), so only that layout sets it.
    fits_orientation = False

    def n_banks(self, cfg) -> int:
        """Number of banks of a table built from :class:`psflut.recipe.TableConfig` ``cfg``."""
        raise NotImplementedError

    def banks_from_basis(self, basis, P, cfg, progress=False):
        """The stored banks from the six basis coefficient arrays.

        Parameters
        ----------
        basis : (6, n_d, n_v, n_u) float64 ndarray
            B-spline coefficients of the basis images (splines are linear, so any bank
            that is a linear combination of the basis is that combination of these).
        P : (3, 3) ndarray
        cfg : TableConfig
        progress : bool

        Returns
        -------
        coef : (n_banks, n_d, n_v, n_u) float32 ndarray
        banks : ndarray
            What the ``banks`` dataset stores (names or orientation nodes).
        """
        raise NotImplementedError

    def bank_weights(self, theta, phi, P, cfg):
        """Banks and weights of orientations, with θ and φ derivatives.

        Parameters
        ----------
        theta, phi : (n,) float64 ndarray, finite, rad

        Returns
        -------
        banks : (n, k) int64 ndarray
        weights : (n, 3, k) float64 ndarray
            Row 0 the weights, rows 1 and 2 their θ and φ derivatives (per rad).
        """
        raise NotImplementedError

    def write_extras(self, f, table) -> None:
        """Datasets beside ``coefficients`` in an open HDF5 file."""
        raise NotImplementedError

    def read_extras(self, f, recipe, path, expected_P):
        """Read and verify what :meth:`write_extras` stored; returns (banks, P)."""
        raise NotImplementedError

    def validation_orientations(self, table, rng, n, theta, phi) -> dict:
        """Orientation sets of :meth:`psflut.PSFTable.validate`: a figure-name prefix ->
        (θ, φ) arrays. The unprefixed set is checked against the tolerances."""
        return {"": (theta, phi)}

    def __repr__(self) -> str:
        return f"<layout {self.name}>"


class DipoleBasis(Layout):
    name = "dipole-basis"
    fits_orientation = True

    def n_banks(self, cfg) -> int:
        return len(BASIS_NAMES)

    def banks_from_basis(self, basis, P, cfg, progress=False):
        return basis.astype(np.float32), np.array(BASIS_NAMES, dtype="S2")

    def bank_weights(self, theta, phi, P, cfg):
        n = theta.size
        w = np.empty((n, 3, 6))
        _weights.basis_bank_weights_batch(theta, phi, np.ones(n), P, w)
        return np.ascontiguousarray(np.broadcast_to(np.arange(6, dtype=np.int64), (n, 6))), w

    def write_extras(self, f, table) -> None:
        f.create_dataset("banks", data=table.banks)
        f.create_dataset("P", data=table.P)

    def read_extras(self, f, recipe, path, expected_P):
        if f["banks"].shape != (6,) or f["P"].shape != (3, 3):  # before reading them
            raise TableError(f"{path}: banks {f['banks'].shape} and P {f['P'].shape}, "
                             "expected (6,) and (3, 3)")
        banks = f["banks"][...]
        P = f["P"][...]
        # Relative to the largest element: the off-diagonal elements of a symmetric pupil
        # are round-off (1e-17) and differ in every digit between equivalent formulas.
        scale = np.abs(expected_P).max()
        if P.shape != (3, 3) or not np.allclose(P, expected_P, rtol=1e-10,
                                                atol=1e-12 * scale):
            raise TableError(f"{path}: the stored pupil-power matrix P does not match "
                             "the recipe's optics (corrupted)")
        if banks.shape != (6,) or tuple(b.decode() for b in banks) != BASIS_NAMES:
            raise TableError(f"{path}: banks {banks!r}, expected {BASIS_NAMES}")
        return banks, P


class OrientationGrid(Layout):
    name = "orientation-grid"

    @staticmethod
    def nodes(cfg) -> tuple[np.ndarray, np.ndarray]:
        """θ and φ nodes (rad) of the grid: θ over [0, π/2], φ over [0, 2π)."""
        n_theta = round(90.0 / cfg.theta_step_deg) + 1
        n_phi = round(360.0 / cfg.phi_step_deg)
        return (np.deg2rad(cfg.theta_step_deg) * np.arange(n_theta),
                np.deg2rad(cfg.phi_step_deg) * np.arange(n_phi))

    def _flat_nodes(self, cfg):
        th, ph = self.nodes(cfg)
        return tuple(a.ravel() for a in np.meshgrid(th, ph, indexing="ij"))

    def n_banks(self, cfg) -> int:
        return math.prod(a.size for a in self.nodes(cfg))

    def banks_from_basis(self, basis, P, cfg, progress=False):
        tt, pp = self._flat_nodes(cfg)
        w = np.empty((tt.size, 3, 6))
        _weights.basis_bank_weights_batch(tt, pp, np.ones(tt.size), P, w)
        coef = np.empty((tt.size,) + basis.shape[1:], np.float32)
        flat = basis.reshape(6, -1)
        for i in tqdm(range(tt.size), desc="orientations", unit="bank", disable=not progress,
                      leave=False):
            coef[i] = (w[i, 0] @ flat).reshape(basis.shape[1:])
        return coef, np.stack([tt, pp], axis=1)

    def bank_weights(self, theta, phi, P, cfg):
        th, ph = self.nodes(cfg)
        n = theta.size
        w = np.empty((n, 3, 16))
        banks = np.empty((n, 16), np.int64)
        _weights.grid_bank_weights_batch(theta, phi, math.radians(cfg.theta_step_deg),
                                         math.radians(cfg.phi_step_deg), th.size, ph.size,
                                         banks, w)
        return banks, w

    def write_extras(self, f, table) -> None:
        f.create_dataset("banks", data=table.banks).attrs["columns"] = "theta_rad,phi_rad"

    def read_extras(self, f, recipe, path, expected_P):
        tt, pp = self._flat_nodes(recipe.table)
        if f["banks"].shape != (tt.size, 2):  # before reading it
            raise TableError(f"{path}: orientation nodes {f['banks'].shape}, expected "
                             f"{(tt.size, 2)}")
        banks = f["banks"][...]
        if banks.shape != (tt.size, 2) or not np.allclose(banks, np.stack([tt, pp], 1)):
            raise TableError(f"{path}: orientation nodes differ from the recipe's grid")
        return banks, expected_P

    def validation_orientations(self, table, rng, n, theta, phi) -> dict:
        # Spatial interpolation alone on grid nodes (checked); with the orientation
        # interpolation at random orientations (reported).
        pick = rng.integers(0, table.n_banks, n)
        return {"": (table.banks[pick, 0], table.banks[pick, 1]),
                "orientation_": (theta, phi)}


#: The layouts by recipe name.
LAYOUTS = {layout.name: layout for layout in (DipoleBasis(), OrientationGrid())}


def get_layout(name: str) -> Layout:
    """The :class:`Layout` of a recipe's ``layout`` value."""
    return LAYOUTS[name]
