"""Crowded fields: candidates whose ROIs overlap fitted together, and one more emitter
where a poor fit's residual asks for it (docs/localize.md, "Crowded fields").

After the single-emitter fits of a chunk, :func:`refine`

1. groups the candidates of each frame whose ROIs overlap (connected components, split
   into groups of at most :data:`MAX_GROUP` nearest neighbours) and fits every group of
   two or more jointly (:func:`psflut.groups.fit_groups`), with the emitters outside the
   group whose model windows reach its pixels held at their estimates (and so the lone
   emitters whose fit is poor and whose neighbours' light reaches them);
2. with an orientation file, matches every emitter again at its fitted position and
   fits again the groups whose orientations change (a close pair's candidates can take
   each other's);
3. tries, for each group (or lone emitter) whose fit is poor (p < ``POOR_FIT_P``), one
   more emitter at the largest smoothed residual at least
   :data:`MIN_NEW_SEPARATION_PX` from its emitters and above :data:`RESIDUAL_SIGMA`
   times its noise: its start is a single-emitter fit of the residual there (with the
   orientation source's rule), then the group is fitted with and without it over the
   same pixels; it is kept when the likelihood ratio 2 Δln L exceeds the χ² quantile of
   :data:`LR_ALPHA` for the parameters it adds. Up to :data:`MAX_ADDED` rounds;
4. after additions, fits the groups again with their neighbours' final estimates,
   matches orientations again, and tests each added emitter again against the final
   fit (removed if it no longer passes);
5. drops the members a group's fit gives no light (counted as ``dropped_close``).

Lone emitters whose fit is good are not touched: on sparse data the results are those
of the single-emitter path, bit for bit.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter
from scipy.sparse.csgraph import connected_components
from scipy.stats import chi2

from ..fit import _PHOTONS_FLOOR, FitResult
from ..groups import fit_groups, model_window
from ..params import BACKGROUND, GAMMA, PHI, PHOTONS, THETA, D, X, Y, param_indices
from ..status import FitStatus
from .settings import POOR_FIT_P

__all__ = ["refine", "clusters", "MAX_GROUP", "MAX_ADDED", "LR_ALPHA"]

#: Emitters fitted together at most; a larger cluster of overlapping ROIs is split into
#: groups of nearest neighbours (the others held at their estimates).
MAX_GROUP = 6
#: Emitters added to one group at most.
MAX_ADDED = 4
#: Level of the likelihood-ratio test of an added emitter (χ² quantile for the
#: parameters it adds; applied only to poor fits, see docs/localize.md for the
#: false-positive rate measured on sparse data).
LR_ALPHA = 1e-3
#: An emitter is added no closer than this to another of its group, px: closer, the
#: residual is a misfit of that emitter's PSF (an orientation off by 2° leaves one at
#: 10⁵ photons), and two emitters that close are not told apart (0.32 µm, below the
#: PSF core's width).
MIN_NEW_SEPARATION_PX = 3.0
#: Width of the box filter that smooths the residual before its maximum is taken, px.
RESIDUAL_BOX_PX = 5
#: An emitter is tried where that smoothed residual exceeds this many times its noise
#: (a missed emitter of 3·10⁴ photons leaves hundreds).
RESIDUAL_SIGMA = 5.0


def clusters(frame, rows, cols, roi: int, max_group: int = MAX_GROUP) -> np.ndarray:
    """Group labels (n,) of candidates: those of one frame whose ROIs (``roi`` px,
    centred on them) overlap, connected; a component larger than ``max_group`` is split
    into groups of its members nearest to each other (seeded at the top-left member).
    Deterministic; labels increase with the first candidate's index."""
    n = frame.size
    labels = np.full(n, -1, np.int64)
    nxt = 0
    order = np.argsort(frame, kind="stable")
    bounds = np.flatnonzero(np.r_[True, np.diff(frame[order]) != 0, True])
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        idx = order[lo:hi]
        r, c = rows[idx], cols[idx]
        near = (np.abs(r[:, None] - r[None]) < roi) & (np.abs(c[:, None] - c[None]) < roi)
        if near.sum() == idx.size:  # nothing overlaps (the diagonal alone)
            labels[idx] = nxt + np.arange(idx.size)
            nxt += idx.size
            continue
        _, comp = connected_components(near, directed=False)
        for s in np.unique(comp):
            mem = np.flatnonzero(comp == s)
            while mem.size:
                seed = mem[np.lexsort((c[mem], r[mem]))[0]]
                dist = np.hypot(r[mem] - r[seed], c[mem] - c[seed])
                take = mem[np.lexsort((mem, dist))[:max_group]]
                labels[idx[take]] = nxt
                nxt += 1
                mem = np.setdiff1d(mem, take)
    # relabel in order of each group's first candidate
    _, first = np.unique(labels, return_index=True)
    order = np.argsort(first)
    remap = np.empty(order.size, np.int64)
    remap[order] = np.arange(order.size)
    return remap[np.unique(labels, return_inverse=True)[1]]


def refine(res: FitResult, spots: dict, photons, shape, read_var, table, settings,
           roi: int, fit_new, counts: dict, rematch=None):
    """The crowded-field stage of a chunk (module docstring).

    Parameters
    ----------
    res : FitResult (n,)
        Single-emitter fits of the candidates ``spots`` (``local``, ``rows``, ``cols``,
        ``theta``, ``phi``, ...; the orientation used where it is not fitted).
    photons : callable
        ``photons(f, r0, r1, c0, c1)``: frame ``f`` of the chunk (local index), rows
        r0 … r1 − 1 and columns c0 … c1 − 1, in photons (NaN where missing); called only
        for the pixels the group fits read.
    shape : (h, w)
        The frames' shape.
    read_var : float or (h, w) ndarray
        The camera term, photons².
    fit_new : callable
        ``fit_new(local, rows, cols, rois, taken) -> (spots, res)``: single-emitter fits
        of residual ROIs (photons) at new candidates with the orientation source's rule
        (an orientation file's entries that the fitted emitters ``taken`` = (local,
        x_px, y_px) are matched to are not given to them);
        ``spots["which"]`` names the candidates it could fit (an orientation file may
        not know one; ``res`` is None when it knows none).
    counts : dict
        Gains ``grouped`` (emitters fitted in a group of two or more), ``added`` and
        ``rematched``; ``dropped_close`` grows by the members a group's fit gives no
        light (N on its floor: a second candidate on one emitter), which are dropped.
    rematch : callable, optional
        With an orientation file: ``rematch(local, x_px, y_px) -> (theta, phi, found,
        molecule_id)``, its one-to-one match at positions. A tilted dipole's brightest
        pixel lies off the emitter, so the candidates of a close pair can take each
        other's orientations; after the joint fits every emitter is matched again at
        its fitted position, and the groups whose orientations change are fitted again.

    Returns
    -------
    res, spots, group_size
        With the added emitters appended.
    """
    n = res.x_nm.size
    counts["grouped"] = counts["added"] = 0
    if n == 0 or PHOTONS not in param_indices(settings.params):
        return res, spots, np.ones(n, np.int64)
    orient_free = THETA in param_indices(settings.params)
    ok = np.flatnonzero(res.status <= FitStatus.HIT_BOUND)
    labels = np.full(n, -1, np.int64)
    labels[ok] = clusters(spots["local"][ok], spots["rows"][ok], spots["cols"][ok], roi)
    multi = [g for g, k in zip(*np.unique(labels[ok], return_counts=True)) if k > 1]
    if not multi and not np.any(res.p_value[ok] < POOR_FIT_P):
        return res, spots, np.ones(n, np.int64)  # nothing overlaps, every fit is good
    st = _State(res, spots, photons, shape, read_var, table, settings, roi, orient_free)
    st.labels = labels
    # groups of two or more, and lone emitters whose fit is poor and whose neighbours'
    # light reaches them (fitted alone, the neighbours held)
    single = set(np.unique(labels[ok])) - set(multi)
    alone = [labels[i] for i in ok if labels[i] in single and res.p_value[i] < POOR_FIT_P
             and st.neighbours(np.array([i])).size]
    if multi or alone:
        st.joint(sorted(multi + alone))
    counts["grouped"] = int(np.sum(np.isin(labels, multi)))
    counts["rematched"] = 0
    if rematch is not None and multi:
        counts["rematched"] = st.rematch(rematch)
    for _ in range(MAX_ADDED):
        poor = np.unique(st.labels[(st.labels >= 0) & (st.res.p_value < POOR_FIT_P)])
        if not poor.size or not st.add_emitters(poor, fit_new):
            break
    if st.res.x_nm.size > n:
        counts["rematched"] += st.final_pass(n, rematch)
    counts["dropped_close"] += st.drop_empty()
    counts["added"] = int(np.isnan(st.spots["ng"]).sum())  # an added emitter has no net gradient
    size = np.ones(st.res.x_nm.size, np.int64)
    valid = st.labels >= 0
    per = np.bincount(st.labels[valid])
    size[valid] = per[st.labels[valid]]
    return st.res, st.spots, size


class _State:
    """The chunk's fits while groups are refitted and emitters added."""

    def __init__(self, res, spots, photons, shape, read_var, table, settings, roi,
                 orient_free):
        n_frames = int(spots["local"].max()) + 1
        self.res = res
        self.spots = {k: np.array(v) for k, v in spots.items()}
        self._convert = photons
        # only the pixels :meth:`convert` fills are read (the boxes of the groups
        # fitted, the residual ROIs): left unset elsewhere, not allocated page by page
        self.photons = np.empty((n_frames, *shape))
        self.read_var = read_var
        self.table, self.settings, self.roi = table, settings, roi
        self.orient_free = orient_free
        self.labels = None
        self.h, self.w = shape
        self.window = model_window(table, roi)

    def convert(self, f, rows, cols) -> None:
        """The bounding box of the ROIs centred at ``rows``, ``cols`` of frame ``f`` into
        the chunk's photon array (:attr:`photons`): what fit_groups reads of a group
        whose in-mask members these are."""
        half = self.roi // 2
        r0, r1 = max(int(np.min(rows)) - half, 0), min(int(np.max(rows)) + half + 1, self.h)
        c0, c1 = max(int(np.min(cols)) - half, 0), min(int(np.max(cols)) + half + 1, self.w)
        self.photons[f, r0:r1, c0:c1] = self._convert(int(f), r0, r1, c0, c1)

    def estimates(self, idx) -> np.ndarray:
        """(k, 8) parameter rows of the current fits ``idx`` (the orientation used or
        fitted)."""
        return _rows(self.res, self.spots, self.orient_free, idx)

    def positions(self, idx):
        """Fitted camera-pixel positions (x_px, y_px) of fits ``idx``."""
        pix = self.table.optics.pixel_size_nm
        return (self.spots["cols"][idx] + self.res.x_nm[idx] / pix,
                self.spots["rows"][idx] + self.res.y_nm[idx] / pix)

    def neighbours(self, members, skip=()):
        """Fitted emitters outside ``members`` (one frame) and ``skip`` whose model
        windows reach their ROIs."""
        sp = self.spots
        fr = sp["local"][members[0]]
        inside = (sp["local"] == fr) & (self.labels >= 0)
        inside[members] = False
        inside[list(skip)] = False
        cand = np.flatnonzero(inside)
        reach = self.roi // 2 + self.window // 2
        near = ((np.abs(sp["rows"][cand, None] - sp["rows"][members][None]) <= reach)
                & (np.abs(sp["cols"][cand, None] - sp["cols"][members][None]) <= reach))
        return cand[near.any(axis=1)]

    def _fit(self, groups):
        """fit_groups of ``groups``, a list of :meth:`_group` entries (frame, rows, cols,
        start rows, fitted, in_mask), as labels 0, 1, ...; and each group's first row."""
        lab, fr, rr, cc, start, fit, msk = [], [], [], [], [], [], []
        for g, (f, r, c, s, fi, ma) in enumerate(groups):
            self.convert(f, r[ma], c[ma])
            lab.append(np.full(r.size, g))
            fr.append(np.full(r.size, f))
            rr.append(r), cc.append(c), start.append(s), fit.append(fi), msk.append(ma)
        cat = np.concatenate
        gf = fit_groups(self.table, self.photons, cat(lab), cat(fr), cat(rr), cat(cc),
                        cat(start), fitted=cat(fit), in_mask=cat(msk),
                        params=self.settings.params, read_var=self.read_var, roi=self.roi)
        return gf, np.cumsum([0] + [g[1].size for g in groups])

    def _group(self, members, extra=None, extra_fitted=True, skip=()):
        """One group's entry for :meth:`_fit`: its members fitted, the neighbours held
        (but ``skip``), and optionally an ``extra`` member (row, col, start row), fitted
        or only its pixels."""
        sp = self.spots
        held = self.neighbours(members, skip)
        allm = np.concatenate([members, held])
        r, c, s = self.centred(allm)
        fit = np.r_[np.ones(members.size, bool), np.zeros(held.size, bool)]
        if extra is not None:
            er, ec, es = extra
            r, c, s = np.r_[r, er], np.r_[c, ec], np.vstack([s, es])
            if not extra_fitted:
                s[-1, PHOTONS] = 0.0
            fit = np.r_[fit, extra_fitted]
        msk = fit.copy()
        if extra is not None:  # its pixels count, fitted or not
            msk[-1] = True
        return sp["local"][members[0]], r, c, s, fit, msk

    def centred(self, idx):
        """ROI centres (rows, cols) at the rounded fitted positions of fits ``idx``,
        inside the frame, and their parameter rows with x, y from those centres."""
        return self._recentred(self.spots["rows"][idx], self.spots["cols"][idx],
                               self.estimates(idx))

    def _recentred(self, rows, cols, est):
        """:meth:`centred` of parameter rows ``est`` (x, y from ``rows``, ``cols``)."""
        pix, half = self.table.optics.pixel_size_nm, self.roi // 2
        est = np.array(est, float)
        xp = cols + est[..., X] / pix
        yp = rows + est[..., Y] / pix
        r = np.clip(np.rint(yp).astype(np.int64), half, self.h - half - 1)
        c = np.clip(np.rint(xp).astype(np.int64), half, self.w - half - 1)
        est[..., X], est[..., Y] = (xp - c) * pix, (yp - r) * pix
        return r, c, est

    def joint(self, group_labels):
        """Fit the groups ``group_labels`` jointly; their members' rows replaced. Fitted
        again, re-centred, where a member reached its x, y bound."""
        mems = [np.flatnonzero(self.labels == g) for g in group_labels]
        for _ in range(2):
            entries = [self._group(m) for m in mems]
            gf, first = self._fit(entries)
            again = []
            for m, a, e in zip(mems, first, entries):
                new = gf.result.rows(np.arange(a, a + m.size))
                self._replace(m, new, e[1], e[2])
                if np.any(new.status == FitStatus.HIT_BOUND):
                    again.append(m)
            mems = again
            if not mems:
                break

    def final_pass(self, n, rematch) -> int:
        """After emitters were added (rows from ``n``): the groups (and the poor lone
        fits with neighbours) fitted again with their neighbours' final estimates held,
        the orientations matched again, the added emitters tested again
        (:meth:`prune`). Returns how many orientations changed."""
        lab = self.labels
        per = np.bincount(lab[lab >= 0])
        first = {g: i for i, g in reversed(list(enumerate(lab))) if g >= 0}
        again = [g for g in first if per[g] > 1 or (
            self.res.p_value[first[g]] < POOR_FIT_P
            and self.neighbours(np.array([first[g]])).size)]
        if again:
            self.joint(sorted(again))
        changed = self.rematch(rematch) if rematch is not None else 0
        self.prune(n)
        return changed

    def rematch(self, rematch) -> int:
        """Match every fit in the orientation file again at its fitted position; refit
        the groups of two or more whose orientations changed. Returns how many
        emitters changed."""
        sp = self.spots
        ok = np.flatnonzero(self.labels >= 0)
        theta, phi, found, mol = rematch(sp["local"][ok], *self.positions(ok))
        changed = found & ((theta != sp["theta"][ok]) | (phi != sp["phi"][ok]))
        k = ok[changed]
        per = np.bincount(self.labels[ok])
        k = k[per[self.labels[k]] > 1]
        if not k.size:
            return 0
        sel = np.isin(ok, k)
        sp["theta"][k], sp["phi"][k], sp["mol"][k] = theta[sel], phi[sel], mol[sel]
        self.joint(sorted(set(self.labels[k].tolist())))
        return int(k.size)

    def _replace(self, idx, new: FitResult, rows, cols):
        """Fits ``idx`` replaced by ``new``, whose x, y are from ROI centres ``rows``,
        ``cols`` (their first ``idx.size``)."""
        self.spots["rows"][idx] = rows[:idx.size]
        self.spots["cols"][idx] = cols[:idx.size]
        old = self.res
        fields = {}
        for k, v in old.__dict__.items():
            if isinstance(v, np.ndarray):
                v = v.copy()
                v[idx] = getattr(new, k)
            elif isinstance(v, dict):
                v = {c: a.copy() for c, a in v.items()}
                for c in v:
                    v[c][idx] = new.crb[c]
            fields[k] = v
        self.res = FitResult(**fields)

    def add_emitters(self, poor, fit_new) -> bool:
        """One more emitter for each group of ``poor``, kept by the likelihood-ratio
        test; whether any was kept."""
        mems = [np.flatnonzero(self.labels == g) for g in poor]
        models, first = self._fit([self._group(m) for m in mems])
        where = [self._residual_peak(models, i, models.result.background[first[i]], m)
                 for i, m in enumerate(mems)]
        found = [i for i, w in enumerate(where) if w is not None]
        if not found:
            return False
        fr = np.array([self.spots["local"][mems[i][0]] for i in found])
        rr = np.array([where[i][0] for i in found])
        cc = np.array([where[i][1] for i in found])
        rois = np.stack([where[i][2] for i in found])
        near = np.flatnonzero(np.isin(self.spots["local"], fr) & (self.labels >= 0))
        taken = (self.spots["local"][near], *self.positions(near))
        sp_new, res_new = fit_new(fr, rr, cc, rois, taken)
        if res_new is None:
            return False
        usable = res_new.status <= FitStatus.HIT_BOUND
        cand = [(found[w], k) for k, w in enumerate(sp_new["which"]) if usable[k]]
        if not cand:
            return False
        est_new = _rows(res_new, sp_new, self.orient_free)
        entries = []
        for i, k in cand:
            extra = self._recentred(rr[sp_new["which"][k]], cc[sp_new["which"][k]],
                                    est_new[k])
            entries.append(self._group(mems[i], extra, True))
            entries.append(self._group(mems[i], extra, False))
        gf, starts = self._fit(entries)
        return self._keep(mems, cand, entries, gf, starts, sp_new)

    def _keep(self, mems, cand, entries, gf, starts, sp_new) -> bool:
        """Apply the likelihood-ratio test to each (with, without) pair of ``entries``."""
        nadd = len(param_indices(self.settings.params)) - 1
        limit = chi2.isf(LR_ALPHA, nadd)
        pix = self.table.optics.pixel_size_nm
        kept = False
        for j, (i, k) in enumerate(cand):
            a, b = starts[2 * j], starts[2 * j + 1]
            alt = gf.result.rows(np.arange(a, starts[2 * j + 1]))
            null = gf.result.rows(np.arange(b, starts[2 * j + 2]))
            m = mems[i]
            new = alt.rows([-1])
            lr = 2.0 * (alt.loglik[0] - null.loglik[0])
            r, c = entries[2 * j][1], entries[2 * j][2]
            xs = c[:m.size] + alt.x_nm[:m.size] / pix
            ys = r[:m.size] + alt.y_nm[:m.size] / pix
            xn, yn = c[-1] + new.x_nm[0] / pix, r[-1] + new.y_nm[0] / pix
            apart = np.all(np.hypot(xs - xn, ys - yn) > MIN_NEW_SEPARATION_PX)
            if not (lr > limit and apart and np.all(alt.status[:m.size] <= FitStatus.HIT_BOUND)
                    and new.status[0] <= FitStatus.HIT_BOUND):
                continue
            kept = True
            self._replace(m, alt.rows(np.arange(m.size)), r, c)
            self._append(new, sp_new, k, r[-1], c[-1], self.labels[m[0]])
        return kept

    def drop_empty(self) -> int:
        """Remove the members of groups whose joint fit gives them no light (N on its
        floor): a second candidate on one emitter, or a ripple; returns how many."""
        empty = np.flatnonzero((self.labels >= 0) & (self.res.status == FitStatus.HIT_BOUND)
                               & (self.res.photons <= _PHOTONS_FLOOR * (1 + 1e-9)))
        if empty.size:
            self._remove(empty)
        return int(empty.size)

    def _remove(self, idx):
        """Rows ``idx`` of the fits, their spots and labels removed."""
        keep = np.setdiff1d(np.arange(self.res.x_nm.size), idx)
        self.res = self.res.rows(keep)
        self.spots = {key: v[keep] for key, v in self.spots.items()}
        self.labels = self.labels[keep]

    def prune(self, first_added) -> int:
        """Test each added emitter again at the final fits: one whose group, fitted
        without it over the same pixels, loses no more likelihood than the test's limit
        is removed (its group keeps that fit). Returns how many were removed."""
        limit = chi2.isf(LR_ALPHA, len(param_indices(self.settings.params)) - 1)
        entries = []
        for k in range(first_added, self.res.x_nm.size):
            mem = np.flatnonzero(self.labels == self.labels[k])
            others = mem[mem != k]
            r, c, est = self.centred(np.array([k]))
            entries.append((k, others, self._group(others, (r[0], c[0], est[0]), False,
                                                   skip=[k])))
        if not entries:
            return 0
        gf, starts = self._fit([e[2] for e in entries])
        gone = []
        for (k, others, e), a in zip(entries, starts):
            without = gf.result.rows(np.arange(a, a + others.size))
            if 2.0 * (self.res.loglik[k] - without.loglik[0]) <= limit:
                gone.append(k)
                self._replace(others, without, e[1], e[2])
        if gone:
            self._remove(np.array(gone))
        return len(gone)

    def _append(self, new, sp_new, k, row, col, label):
        """Add fitted emitter ``new`` (one row) with the new candidates' spot ``k``."""
        old = self.res
        fields = {}
        for name, v in old.__dict__.items():
            if isinstance(v, np.ndarray):
                v = np.concatenate([v, getattr(new, name)])
            elif isinstance(v, dict):
                v = {c: np.concatenate([a, new.crb[c]]) for c, a in v.items()}
            fields[name] = v
        self.res = FitResult(**fields)
        sp = self.spots
        add = {"local": sp_new["local"][k], "rows": row, "cols": col,
               "theta": new.theta[0] if self.orient_free else sp_new["theta"][k],
               "phi": new.phi[0] if self.orient_free else sp_new["phi"][k],
               "mol": sp_new["mol"][k], "ng": np.nan}
        for key in sp:
            sp[key] = np.append(sp[key], add.get(key, -1))
        self.labels = np.append(self.labels, label)

    def _residual_peak(self, models, i, bg, members):
        """Where group i's residual, smoothed, is largest at least
        :data:`MIN_NEW_SEPARATION_PX` from its members' fitted positions: (row, col) of a
        ROI centre inside the frame, and the residual ROI there (photons, the group's
        other light taken away); None when no residual is left there."""
        _, r0, c0, hh, ww = models.boxes[i]
        fr = self.spots["local"][members[0]]
        mu, data = models.model[i], models.data[i]
        smooth = uniform_filter(np.nan_to_num(data - mu), RESIDUAL_BOX_PX, mode="constant")
        smooth[np.isnan(mu)] = -np.inf
        yy, xx = np.mgrid[r0:r0 + hh, c0:c0 + ww]
        for x, y in zip(*self.positions(members)):  # not on an emitter already fitted:
            smooth[np.hypot(xx - x, yy - y) < MIN_NEW_SEPARATION_PX] = -np.inf  # a misfit
        k = int(np.argmax(smooth))
        # in noise units: the box mean of Poisson residuals has variance ≈ mean μ / box²
        i, j, b = k // ww, k % ww, RESIDUAL_BOX_PX // 2
        window = mu[max(i - b, 0):i + b + 1, max(j - b, 0):j + b + 1]
        noise = np.sqrt(max(np.nansum(window) / RESIDUAL_BOX_PX ** 2, 1e-12)) / RESIDUAL_BOX_PX
        if not smooth.flat[k] > RESIDUAL_SIGMA * noise:
            return None
        half = self.roi // 2
        r = int(np.clip(r0 + k // ww, half, self.h - half - 1))
        c = int(np.clip(c0 + k % ww, half, self.w - half - 1))
        self.convert(fr, [r], [c])
        roi = self.photons[fr, r - half:r + half + 1, c - half:c + half + 1].copy()
        # the group's own light (μ − camera term − bg) where the ROI overlaps its box
        rv = np.broadcast_to(self.read_var, (self.h, self.w))
        a0, a1 = max(r - half, r0), min(r + half + 1, r0 + hh)
        b0, b1 = max(c - half, c0), min(c + half + 1, c0 + ww)
        if a0 < a1 and b0 < b1:
            own = mu[a0 - r0:a1 - r0, b0 - c0:b1 - c0] - rv[a0:a1, b0:b1] - bg
            roi[a0 - r + half:a1 - r + half, b0 - c + half:b1 - c + half] -= np.nan_to_num(own)
        return r, c, np.nan_to_num(roi)


def _rows(res, spots, orient_free, idx=slice(None)) -> np.ndarray:
    """(k, 8) parameter rows of fits ``res`` (rows ``idx``) of candidates ``spots``."""
    th = res.theta if orient_free else spots["theta"]
    ph = res.phi if orient_free else spots["phi"]
    cols = {X: res.x_nm, Y: res.y_nm, D: res.d_nm, PHOTONS: res.photons,
            BACKGROUND: res.background, THETA: th, PHI: ph, GAMMA: res.gamma}
    return np.stack([cols[q][idx] for q in range(len(cols))], axis=1)
