"""Crowded fields: candidates whose ROIs overlap fitted together, fresh starts for the
groups a wrong optimum holds, and more emitters where a poor fit asks for them
(docs/localize.md, "Crowded fields").

After the single-emitter fits of a chunk, :func:`refine`

1. groups the candidates of each frame whose ROIs overlap (connected components, split
   into groups of at most :data:`MAX_GROUP` nearest neighbours), with the candidates
   the single-emitter fit found no signal in (their ROI's rim held a neighbour's
   light), and fits every group of two or more jointly
   (:func:`psflut.groups.fit_groups`), with the emitters outside the group whose model
   windows reach its pixels held at their estimates (and so the lone emitters whose fit
   is poor and whose neighbours' light reaches them); a member on its offset bound is
   re-centred, up to :data:`RECENTRE_ROUNDS` times;
2. with an orientation file, matches every emitter again at its fitted position and
   fits again the groups whose orientations change (a close pair's candidates can take
   each other's); forms the groups again at the fitted positions;
3. starts the poor groups (p < ``POOR_FIT_P``) afresh (:meth:`_State.restarts`): a
   member moved to its orientation-file entry where that lies far from its fit, and
   the members whose ROIs fit worst started from a single-emitter fit of their ROI
   with the rest of the group's light taken away; the better likelihood wins;
4. tries, for each poor group (or lone emitter), more emitters: with an orientation
   file, its entries that no emitter holds inside the group's ROIs (all at once); then
   one at the largest smoothed residual at least :data:`MIN_NEW_SEPARATION_PX` from its
   emitters and above :data:`RESIDUAL_SIGMA` times its noise, started from a
   single-emitter fit of the residual there (with the orientation source's rule). The
   group is fitted with and without them over the same pixels; they are kept when the
   likelihood ratio 2 Δln L exceeds the χ² quantile of :data:`LR_ALPHA` for the
   parameters they add. Up to :data:`MAX_ADDED` rounds;
5. after additions, forms the groups again, fits them with their neighbours' final
   estimates, matches orientations again, restarts the poor ones and tests each added
   emitter (and each candidate that had no signal) again against the final fit
   (removed if it no longer passes);
6. drops the members a group's fit gives no light (counted as ``dropped_close``).

Lone emitters whose fit is good are not touched: on sparse data the results are those
of the single-emitter path, bit for bit.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter
from scipy.sparse.csgraph import connected_components
from scipy.stats import chi2

from .._roi import rim
from ..fit import _PHOTONS_FLOOR, FitResult
from ..gof import deviance
from ..groups import fit_groups, model_window
from ..params import BACKGROUND, GAMMA, PHI, PHOTONS, THETA, D, X, Y, param_indices
from ..status import FitStatus
from .settings import POOR_FIT_P

__all__ = ["refine", "clusters", "MAX_GROUP", "MAX_ADDED", "LR_ALPHA"]

#: Emitters fitted together at most; a larger cluster of overlapping ROIs is split into
#: groups of nearest neighbours (the others held at their estimates). Groups fitted with
#: their neighbours held converge block by block, and a wrong optimum of one block
#: holds the next: at 0.15 /µm² (``scripts/bench_crowded.py``, three seeds) groups of
#: at most 6 left the lateral RMSE at 1.9–3.5× the CRB, 16 at 1.0–1.4×, and larger ones
#: cost more time than they gained (32: 2.3× the time at 0.3 /µm²).
MAX_GROUP = 16
#: Rounds of additions (each: the orientation file's entries, then one emitter at the
#: residual, for every poor group).
MAX_ADDED = 4
#: Level of the likelihood-ratio test of an added emitter (χ² quantile for the
#: parameters it adds; applied only to poor fits, see docs/localize.md for the
#: false-positive rate measured on sparse data).
LR_ALPHA = 1e-3
#: An emitter is added no closer than this to another of its group, px: closer, the
#: residual is a misfit of that emitter's PSF (an orientation off by 2° leaves one at
#: 10⁵ photons), and the residual does not tell two emitters that close apart (0.32 µm,
#: below the PSF core's width; an orientation file's entry does: :meth:`_State.add_listed`).
MIN_NEW_SEPARATION_PX = 3.0
#: A member that ends on its offset bound is re-centred and its group fitted again up to
#: this many times: a candidate on another emitter's lobe that was given a neighbour's
#: orientation walks to that neighbour, up to ~3 px per fit.
RECENTRE_ROUNDS = 5
#: A restart of a poor group (:meth:`_State.restart`) is kept when it gains this much
#: log-likelihood (a different optimum, not the same one found again).
RESTART_GAIN = 1.0
#: Members of a poor group restarted per round: those whose ROIs' deviance exceeds its
#: expectation most.
RESTART_MEMBERS = 3
#: A member of a poor group whose orientation-file entry lies farther than this from its
#: fit, px, is tried at the entry (:meth:`_State.relocate`).
RELOCATE_PX = 2.0
#: Rounds of restarts (each can move another member of a group out of its wrong optimum).
RESTART_ROUNDS = 3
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
           roi: int, fit_new, counts: dict, listing=None):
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
    listing : optional
        With an orientation file, the file for this chunk's frames (local indices):
        ``listing.match(local, x_px, y_px) -> (theta, phi, found, molecule_id)``, its
        one-to-one match at positions; ``listing.positions(local, x_px, y_px) -> (x, y,
        found)``, the positions of the entries matched; ``listing.unmatched(local,
        x_px, y_px) -> dict`` (``x``, ``y``, ``theta``, ``phi``, ``id``), the entries of
        one frame matched to none of the emitters at x_px, y_px. A tilted dipole's
        brightest pixel lies off the emitter, so the candidates of a close pair can take
        each other's orientations: after the joint fits every emitter is matched again
        at its fitted position, and the groups whose orientations change are fitted
        again. A poor group is tried with its members moved to their entries' positions
        where those are far from their fits (:meth:`_State.relocate`), and with the
        unmatched entries in its ROIs added (:meth:`_State.add_listed`): two emitters
        closer than :data:`MIN_NEW_SEPARATION_PX` are detected as one, and their
        residual is a misfit that the residual rule does not take.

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
    res, quiet = _quiet_starts(res, spots, photons, roi)
    ok = np.flatnonzero((res.status <= FitStatus.HIT_BOUND) | quiet)
    labels = np.full(n, -1, np.int64)
    labels[ok] = clusters(spots["local"][ok], spots["rows"][ok], spots["cols"][ok], roi)
    multi = [g for g, k in zip(*np.unique(labels[ok], return_counts=True)) if k > 1]
    if not multi and not np.any(res.p_value[ok] < POOR_FIT_P):
        return res, spots, np.ones(n, np.int64)  # nothing overlaps, every fit is good
    st = _State(res, spots, photons, shape, read_var, table, settings, roi, orient_free)
    st.labels = labels
    st.spots["quiet"] = quiet.astype(float)  # tested like an added emitter (prune)
    for i in np.flatnonzero(quiet):  # a quiet candidate far from others stays unfitted
        if not st._crowded(np.flatnonzero(labels == labels[i])):
            labels[i] = -1
    _stages(st, n, multi, quiet, fit_new, listing, counts)
    size = np.ones(st.res.x_nm.size, np.int64)
    valid = st.labels >= 0
    per = np.bincount(st.labels[valid])
    size[valid] = per[st.labels[valid]]
    return st.res, st.spots, size


def _stages(st, n, multi, quiet, fit_new, listing, counts) -> None:
    """:func:`refine`'s steps on the state ``st`` of ``n`` fits, ``multi`` the labels of
    the groups of two or more, ``quiet`` (n,) the candidates without signal."""
    labels, res = st.labels, st.res
    ok = np.flatnonzero(labels >= 0)
    # groups of two or more, and lone emitters whose fit is poor and whose neighbours'
    # light reaches them (fitted alone, the neighbours held)
    single = set(np.unique(labels[ok])) - set(multi)
    alone = [labels[i] for i in ok if labels[i] in single and res.p_value[i] < POOR_FIT_P
             and st.neighbours(np.array([i])).size]
    if multi or alone:
        st.joint(sorted(multi + alone))
    counts["grouped"] = int(np.sum(np.isin(labels, multi)))
    counts["rematched"] = 0
    if listing is not None and multi:
        counts["rematched"] = st.rematch(listing.match)
    moved = st.regroup() if multi or alone else []
    if moved:
        st.joint(moved)
    st.restarts(fit_new, listing)
    adders = [] if listing is None else [lambda g: st.add_listed(g, listing.unmatched, fit_new)]
    adders.append(lambda g: st.add_emitters(g, fit_new))
    for _ in range(MAX_ADDED):
        kept = False
        for add in adders:
            poor = st.poor()
            kept = (add(poor) if poor.size else False) or kept
        if not kept:
            break
    if st.res.x_nm.size > n or np.any(quiet & (st.labels[:n] >= 0)):
        counts["rematched"] += st.final_pass(n, listing, fit_new)
    counts["dropped_close"] += st.drop_empty()
    counts["added"] = int(np.isnan(st.spots["ng"]).sum())  # an added emitter has no net gradient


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
        self._rows_of = None  # :meth:`in_frame`
        self._converted = set()  # the boxes :meth:`convert` filled
        self.h, self.w = shape
        self.window = model_window(table, roi)

    def convert(self, f, rows, cols) -> None:
        """The bounding box of the ROIs centred at ``rows``, ``cols`` of frame ``f`` into
        the chunk's photon array (:attr:`photons`): what fit_groups reads of a group
        whose in-mask members these are."""
        half = self.roi // 2
        r0, r1 = max(int(np.min(rows)) - half, 0), min(int(np.max(rows)) + half + 1, self.h)
        c0, c1 = max(int(np.min(cols)) - half, 0), min(int(np.max(cols)) + half + 1, self.w)
        if (f, r0, r1, c0, c1) not in self._converted:
            self._converted.add((f, r0, r1, c0, c1))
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

    def poor(self) -> np.ndarray:
        """Labels of the groups (or lone emitters) whose fit is poor (p < POOR_FIT_P)."""
        return np.unique(self.labels[(self.labels >= 0) & (self.res.p_value < POOR_FIT_P)])

    def _taken(self, frames, exclude=()):
        """(local, x_px, y_px) of the fitted emitters in ``frames`` but ``exclude``: the
        ones an orientation file's entries are already matched to, for ``fit_new``."""
        here = np.flatnonzero(np.isin(self.spots["local"], frames) & (self.labels >= 0))
        here = np.setdiff1d(here, exclude)
        return (self.spots["local"][here], *self.positions(here))

    def _crowded(self, members) -> bool:
        """Whether ``members`` are two or more or have neighbours."""
        return members.size > 1 or self.neighbours(members).size > 0

    def in_frame(self, f) -> np.ndarray:
        """The rows of frame ``f`` (indexed once per set of rows)."""
        if self._rows_of is None:
            local = self.spots["local"]
            order = np.argsort(local, kind="stable")
            frames, start = np.unique(local[order], return_index=True)
            self._rows_of = dict(zip(frames.tolist(), np.split(order, start[1:])))
        return self._rows_of.get(int(f), np.zeros(0, np.int64))

    def neighbours(self, members, skip=()):
        """Fitted emitters outside ``members`` (one frame) and ``skip`` whose model
        windows reach their ROIs."""
        sp = self.spots
        cand = self.in_frame(sp["local"][members[0]])
        out = np.concatenate([np.asarray(members, np.int64), np.asarray(skip, np.int64)])
        cand = cand[(self.labels[cand] >= 0) & ~(cand[:, None] == out[None]).any(axis=1)]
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
        (but ``skip``), and optionally ``extra`` members (rows, cols, start rows: one
        or k of each) last, fitted or only their pixels."""
        sp = self.spots
        held = self.neighbours(members, skip)
        allm = np.concatenate([members, held])
        r, c, s = self.centred(allm)
        fit = np.r_[np.ones(members.size, bool), np.zeros(held.size, bool)]
        msk = fit.copy()
        if extra is not None:
            er, ec, es = np.atleast_1d(extra[0]), np.atleast_1d(extra[1]), np.atleast_2d(extra[2])
            r, c, s = np.r_[r, er], np.r_[c, ec], np.vstack([s, es])
            if not extra_fitted:
                s[-er.size:, PHOTONS] = 0.0
            fit = np.r_[fit, np.full(er.size, extra_fitted)]
            msk = np.r_[msk, np.ones(er.size, bool)]  # their pixels count, fitted or not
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
        for _ in range(RECENTRE_ROUNDS):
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

    def final_pass(self, n, listing, fit_new) -> int:
        """After emitters were added (rows from ``n``) or quiet candidates fitted in
        groups: the groups (and the poor lone
        fits with neighbours) fitted again with their neighbours' final estimates held,
        the orientations matched again, the added emitters tested again
        (:meth:`prune`). Returns how many orientations changed."""
        self.regroup()
        lab = self.labels
        per = np.bincount(lab[lab >= 0])
        first = {g: i for i, g in reversed(list(enumerate(lab))) if g >= 0}
        again = [g for g in first if per[g] > 1 or (
            self.res.p_value[first[g]] < POOR_FIT_P
            and self.neighbours(np.array([first[g]])).size)]
        if again:
            self.joint(sorted(again))
        changed = self.rematch(listing.match) if listing is not None else 0
        self.restarts(fit_new, listing)
        self.prune(n)
        return changed

    def regroup(self) -> list:
        """Groups formed again at the fitted positions (a joint fit moves emitters; an
        added emitter joins the group that asked for it, and its ROI may reach another):
        the labels replaced. Returns the labels of the groups of two or more whose
        members changed."""
        ok = np.flatnonzero(self.labels >= 0)
        r, c, _ = self.centred(ok)
        new = np.full_like(self.labels, -1)
        new[ok] = clusters(self.spots["local"][ok], r, c, self.roi)
        changed = []
        for g in np.unique(new[ok]):
            mem = np.flatnonzero(new == g)
            old = np.unique(self.labels[mem])
            if mem.size > 1 and (old.size > 1 or np.sum(self.labels == old[0]) != mem.size):
                changed.append(int(g))
        self.labels = new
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

    def restarts(self, fit_new, listing=None) -> None:
        """Poor groups of two or more or with neighbours (a lone emitter would start
        where its own fit did) started afresh: with an orientation file, their members
        moved to their entries (:meth:`relocate`), then :meth:`restart`; up to
        :data:`RESTART_ROUNDS` times while a group changes."""
        steps = [] if listing is None else [lambda g: self.relocate(g, listing)]
        steps.append(lambda g: self.restart(g, fit_new))
        for _ in range(RESTART_ROUNDS):
            changed = 0
            for step in steps:
                poor = [g for g in self.poor() if self._crowded(np.flatnonzero(self.labels == g))]
                changed += step(poor) if poor else 0
            if not changed:
                break

    def relocate(self, poor, listing) -> int:
        """Poor groups tried with a member moved to the position of the orientation-file
        entry it is matched to, where that lies more than :data:`RELOCATE_PX` from its
        fit (a candidate on a neighbour's lobe is pulled into a wrong optimum, and its
        ROI may not reach its emitter): the group fitted with the member started there
        (d, N as fitted) and as it is, over the same pixels (both ROIs); the best gain
        above :data:`RESTART_GAIN` per group is kept. Returns how many groups changed."""
        pix = self.table.optics.pixel_size_nm
        ok = np.flatnonzero(self.labels >= 0)
        ex, ey, found = listing.positions(self.spots["local"][ok], *self.positions(ok))
        at = np.full(self.labels.size, -1)
        at[ok] = np.arange(ok.size)
        pairs, which = [], []
        for i, g in enumerate(poor):
            m = np.flatnonzero(self.labels == g)
            xs, ys = self.positions(m)
            q = at[m]
            far = found[q] & (np.hypot(ex[q] - xs, ey[q] - ys) > RELOCATE_PX)
            if far.any():
                f, r, c, st, _, _ = self._group(m)
            for j in np.flatnonzero(far):
                est = st[j].copy()
                rn, cn = int(np.rint(ey[q[j]])), int(np.rint(ex[q[j]]))
                est[X], est[Y] = (ex[q[j]] - cn) * pix, (ey[q[j]] - rn) * pix
                rn, cn, est = self._recentred(rn, cn, est)
                # as it is, with the new ROI's pixels; moved, with the old ROI's pixels
                base = self._group(m, (rn, cn, st[j]), False)
                alt = tuple(v.copy() for v in base[1:4])
                alt[0][j], alt[1][j], alt[2][j] = rn, cn, est
                alt[0][-1], alt[1][-1], alt[2][-1] = r[j], c[j], st[j]
                alt[2][-1, PHOTONS] = 0.0
                pairs += [base, (f, *alt, base[4], base[5])]
                which.append((i, m))
        if not pairs:
            return 0
        gf, starts = self._fit(pairs)
        best = {}
        for q, (i, m) in enumerate(which):
            a, b = starts[2 * q], starts[2 * q + 1]
            gain = gf.result.loglik[b] - gf.result.loglik[a]
            if gain > max(RESTART_GAIN, best.get(i, (-np.inf,))[0]):
                best[i] = (gain, b, m, pairs[2 * q + 1])
        for _, b, m, e in best.values():
            self._replace(m, gf.result.rows(np.arange(b, b + m.size)), e[1], e[2])
        changed = sorted(int(self.labels[v[2][0]]) for v in best.values())
        if changed:
            self.joint(changed)  # over the group's own pixels again
        return len(changed)

    def restart(self, poor, fit_new) -> int:
        """Poor groups fitted again from fresh starts, against a wrong optimum (in a
        crowded frame the single-emitter starts are biased by the neighbours' light, and
        a wrong defocus is a local optimum of the joint likelihood): each of the
        :data:`RESTART_MEMBERS` members whose ROIs the fit describes worst (by deviance)
        in turn is started from a single-emitter fit (the fitter's own start, a scan
        over d) of its ROI with the group's other light taken away, the others at their
        estimates, over the same pixels. The best of these likelihoods, where it exceeds
        the group's by :data:`RESTART_GAIN`, is kept. Returns how many groups changed."""
        mems = [np.flatnonzero(self.labels == g) for g in poor]
        entries = [self._group(m) for m in mems]
        gf, first = self._fit(entries)
        who, rois = self._restart_rois(mems, entries, gf, first)
        ii, jj = np.array([i for i, _ in who]), np.array([j for _, j in who])
        fr = self.spots["local"][[mems[i][0] for i in ii]]
        rr = np.array([entries[i][1][j] for i, j in who])
        cc = np.array([entries[i][2][j] for i, j in who])
        sp_new, res_new = fit_new(fr, rr, cc, rois, self._taken(fr, np.concatenate(mems)))
        if res_new is None:
            return 0
        est_new = _rows(res_new, sp_new, self.orient_free)
        alts, which = [], []
        for k, w in enumerate(sp_new["which"]):
            if res_new.status[k] <= FitStatus.HIT_BOUND:
                f, r, c, st, fit, msk = entries[ii[w]]
                st = st.copy()  # the same ROIs (pixels), so that the likelihoods compare
                st[jj[w]] = est_new[k]
                alts.append((f, r, c, st, fit, msk))
                which.append((ii[w], jj[w], k))
        if not alts:
            return 0
        alt, starts = self._fit(alts)
        best = {}
        for a, (i, j, k) in zip(starts, which):
            ll = alt.result.loglik[a]
            if ll > max(gf.result.loglik[first[i]] + RESTART_GAIN, best.get(i, (-np.inf,))[0]):
                best[i] = (ll, a, j, k)
        for i, (_, a, j, k) in best.items():
            m = mems[i]
            self._replace(m, alt.result.rows(np.arange(a, a + m.size)), entries[i][1],
                          entries[i][2])
            if not self.orient_free:  # the orientation the restart was matched to
                for key in ("theta", "phi", "mol"):
                    self.spots[key][m[j]] = sp_new[key][k]
        changed = sorted(int(self.labels[mems[i][0]]) for i in best)
        if changed:
            self.joint(changed)  # re-centred where a member ended on its bound
        return len(changed)

    def _restart_rois(self, mems, entries, gf, first):
        """For :meth:`restart`: the members (group i, member j) to restart, and their
        ROIs (k, R, R) in photons with the light of the rest of the group (its fit
        ``gf``, groups from rows ``first``, less the member's own model) taken away."""
        half = self.roi // 2
        who, wins = [], []
        for i, (m, e) in enumerate(zip(mems, entries)):
            _, r0, c0, _, _ = gf.boxes[i]
            win = [(slice(e[1][j] - half - r0, e[1][j] + half + 1 - r0),
                    slice(e[2][j] - half - c0, e[2][j] + half + 1 - c0)) for j in range(m.size)]
            excess = [-_excess_deviance(gf.data[i][w], gf.model[i][w]) for w in win]
            for j in sorted(np.argsort(excess, kind="stable")[:RESTART_MEMBERS]):
                who.append((i, int(j)))
                wins.append(win[j])
        # each member's own model: it alone over its ROI, held (only bg fitted)
        own, _ = self._fit([(entries[i][0], entries[i][1][[j]], entries[i][2][[j]],
                             entries[i][3][[j]], np.zeros(1, bool), np.ones(1, bool))
                            for i, j in who])
        rois = []
        for q, ((i, j), w) in enumerate(zip(who, wins)):
            f, r, c = entries[i][0], entries[i][1][j], entries[i][2][j]
            # the group's model less the member's own light, less the group's bg
            others = (gf.model[i][w] - own.model[q] + own.result.background[q]
                      - gf.result.background[first[i]])
            rois.append(self.photons[f, r - half:r + half + 1, c - half:c + half + 1]
                        - np.nan_to_num(others))
        return who, np.stack(rois)

    def add_listed(self, poor, unlisted, fit_new) -> bool:
        """For each group of ``poor``, the orientation-file entries that no emitter is
        matched to inside its members' ROIs (each entry to one group) added together,
        at their entries' positions and orientations: one farther than
        :data:`MIN_NEW_SEPARATION_PX` from the members starts from a single-emitter fit
        of the ROI at its entry with the group's light taken away (``fit_new``), where
        that fit is usable; the others (two emitters detected as one: the residual is a
        misfit) with the nearest member's d and half its N. They are kept
        by the likelihood-ratio test for all of them (:meth:`prune` tests each again at
        the end). Whether any was kept."""
        pix = self.table.optics.pixel_size_nm
        found = self._free_entries(poor, unlisted)
        if not found:
            return False
        mems = [m for m, _ in found]
        models, first = self._fit([self._group(m) for m in mems])
        new, far = [], []  # every entry started from its nearest member, ...
        for i, (m, entries) in enumerate(found):
            f = self.spots["local"][m[0]]
            xs, ys = self.positions(m)
            for ex, ey, theta, phi, mol in entries:
                dist = np.hypot(xs - ex, ys - ey)
                est = self.estimates(m[[np.argmin(dist)]])[0]
                rr, cc = int(np.rint(ey)), int(np.rint(ex))
                est[X], est[Y] = (ex - cc) * pix, (ey - rr) * pix
                est[THETA], est[PHI], est[PHOTONS] = theta, phi, 0.5 * est[PHOTONS]
                new.append((i, *self._recentred(rr, cc, est), f, theta, phi, mol))
                if dist.min() >= MIN_NEW_SEPARATION_PX:
                    far.append(self._residual_roi(models, i, models.result.background[first[i]],
                                                  f, rr, cc) + (i, len(new) - 1))
        # ... or, far from them, from its residual fit where that is usable
        for k, fitted in self._listed_fits(far, mems, fit_new):
            new[k] = fitted
        owner = np.array([v[0] for v in new])
        cand, entries = [], []
        for i in np.unique(owner):
            ks = list(np.flatnonzero(owner == i))
            extra = (np.array([new[k][1] for k in ks]), np.array([new[k][2] for k in ks]),
                     np.stack([new[k][3] for k in ks]))
            cand.append((i, ks))
            entries += [self._group(mems[i], extra, True), self._group(mems[i], extra, False)]
        gf, starts = self._fit(entries)
        sp_new = {key: np.array([v[4 + q] for v in new])
                  for q, key in enumerate(("local", "theta", "phi", "mol"))}
        sp_new["mol"] = sp_new["mol"].astype(np.int64)
        return self._keep(mems, cand, entries, gf, starts, sp_new, apart_px=0.0)

    def _free_entries(self, poor, unlisted) -> list:
        """For :meth:`add_listed`: (members, entries) of the groups of ``poor`` with
        orientation-file entries that no emitter is matched to inside their members'
        ROIs, each entry (x, y, θ, φ, id) given to one group."""
        half = self.roi // 2
        out, used, by_frame = [], set(), {}
        for g in poor:
            m = np.flatnonzero(self.labels == g)
            f = int(self.spots["local"][m[0]])
            if f not in by_frame:
                here = self.in_frame(f)
                by_frame[f] = unlisted(f, *self.positions(here[self.labels[here] >= 0]))
            free = by_frame[f]
            r, c = self.spots["rows"][m], self.spots["cols"][m]
            inside = ((np.abs(free["y"][:, None] - r[None]) <= half + 0.5)
                      & (np.abs(free["x"][:, None] - c[None]) <= half + 0.5)).any(axis=1)
            take = [e for e in np.flatnonzero(inside) if (f, e) not in used]
            used.update((f, e) for e in take)
            if take:
                out.append((m, [tuple(free[k][e] for k in ("x", "y", "theta", "phi", "id"))
                                for e in take]))
        return out

    def _listed_fits(self, far, mems, fit_new) -> list:
        """For :meth:`add_listed`: single-emitter fits of the residual ROIs ``far``
        (row, col, ROI, group, slot); the usable ones as (slot, (group, row, col, start
        row, frame, θ, φ, molecule id))."""
        if not far:
            return []
        rr, cc, rois, owner, slot = (np.array(v) for v in zip(*far))
        fr = self.spots["local"][[mems[i][0] for i in owner]]
        sp_new, res_new = fit_new(fr, rr, cc, rois, self._taken(fr))
        if res_new is None:
            return []
        est_new = _rows(res_new, sp_new, self.orient_free)
        out = []
        for k, w in enumerate(sp_new["which"]):
            if res_new.status[k] <= FitStatus.HIT_BOUND:
                r, c, est = self._recentred(rr[w], cc[w], est_new[k])
                out.append((slot[w], (owner[w], r, c, est, sp_new["local"][k],
                                      sp_new["theta"][k], sp_new["phi"][k], sp_new["mol"][k])))
        return out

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
        sp_new, res_new = fit_new(fr, rr, cc, rois, self._taken(fr))
        if res_new is None:
            return False
        usable = res_new.status <= FitStatus.HIT_BOUND
        cand = [(found[w], [k]) for k, w in enumerate(sp_new["which"]) if usable[k]]
        if not cand:
            return False
        est_new = _rows(res_new, sp_new, self.orient_free)
        entries = []
        for i, (k,) in cand:
            extra = self._recentred(rr[sp_new["which"][k]], cc[sp_new["which"][k]],
                                    est_new[k])
            entries.append(self._group(mems[i], extra, True))
            entries.append(self._group(mems[i], extra, False))
        gf, starts = self._fit(entries)
        return self._keep(mems, cand, entries, gf, starts, sp_new)

    def _keep(self, mems, cand, entries, gf, starts, sp_new,
              apart_px=MIN_NEW_SEPARATION_PX) -> bool:
        """Apply the likelihood-ratio test to each (with, without) pair of ``entries``
        for ``cand`` = (group i, the new candidates' spots ks added to it, last in the
        entry): kept when 2 Δln L exceeds the χ² quantile for the parameters they add,
        every fit is usable and none is closer than ``apart_px`` to a member."""
        nadd = len(param_indices(self.settings.params)) - 1
        pix = self.table.optics.pixel_size_nm
        kept = False
        for j, (i, ks) in enumerate(cand):
            a, b = starts[2 * j], starts[2 * j + 1]
            alt = gf.result.rows(np.arange(a, starts[2 * j + 1]))
            null = gf.result.rows(np.arange(b, starts[2 * j + 2]))
            m, k = mems[i], len(ks)
            new = alt.rows(np.arange(alt.x_nm.size - k, alt.x_nm.size))
            lr = 2.0 * (alt.loglik[0] - null.loglik[0])
            r, c = entries[2 * j][1], entries[2 * j][2]
            xs = c[:m.size] + alt.x_nm[:m.size] / pix
            ys = r[:m.size] + alt.y_nm[:m.size] / pix
            xn, yn = c[-k:] + new.x_nm / pix, r[-k:] + new.y_nm / pix
            apart = np.all(np.hypot(xs[:, None] - xn, ys[:, None] - yn) >= apart_px)
            if not (lr > chi2.isf(LR_ALPHA, k * nadd) and apart
                    and np.all(alt.status[:m.size] <= FitStatus.HIT_BOUND)
                    and np.all(new.status <= FitStatus.HIT_BOUND)):
                continue
            kept = True
            self._replace(m, alt.rows(np.arange(m.size)), r, c)
            for q, kk in enumerate(ks):
                self._append(new.rows([q]), sp_new, kk, r[r.size - k + q], c[c.size - k + q],
                             self.labels[m[0]])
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
        self._rows_of = None

    def prune(self, first_added) -> int:
        """Test each added emitter (rows from ``first_added``), and each candidate in
        which the single-emitter fit found no signal, at the final fits: its group is
        fitted with and without it over the same pixels (its ROI's included), and one whose
        group loses no more likelihood without it than the test's limit is removed (its
        group keeps that fit). Returns how many were removed."""
        limit = chi2.isf(LR_ALPHA, len(param_indices(self.settings.params)) - 1)
        entries, tests = [], []
        quiet = np.flatnonzero((self.spots["quiet"][:first_added] > 0)
                               & (self.labels[:first_added] >= 0))
        for k in np.r_[quiet, first_added:self.res.x_nm.size]:
            mem = np.flatnonzero(self.labels == self.labels[k])
            j = int(np.flatnonzero(mem == k)[0])
            f, r, c, st, fit, msk = self._group(mem)
            st0, fit0 = st.copy(), fit.copy()
            st0[j, PHOTONS], fit0[j] = 0.0, False
            entries += [(f, r, c, st, fit, msk), (f, r, c, st0, fit0, msk)]
            tests.append((k, mem, j, r, c))
        if not tests:
            return 0
        gf, starts = self._fit(entries)
        gone = []
        for q, (k, mem, j, r, c) in enumerate(tests):
            a, b = starts[2 * q], starts[2 * q + 1]
            if 2.0 * (gf.result.loglik[a] - gf.result.loglik[b]) <= limit:
                gone.append(k)
                keep = np.delete(np.arange(mem.size), j)
                if keep.size:
                    self._replace(mem[keep], gf.result.rows(b + keep), np.delete(r, j),
                                  np.delete(c, j))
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
        self._rows_of = None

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
        pi, pj, b = k // ww, k % ww, RESIDUAL_BOX_PX // 2
        window = mu[max(pi - b, 0):pi + b + 1, max(pj - b, 0):pj + b + 1]
        noise = np.sqrt(max(np.nansum(window) / RESIDUAL_BOX_PX ** 2, 1e-12)) / RESIDUAL_BOX_PX
        if not smooth.flat[k] > RESIDUAL_SIGMA * noise:
            return None
        return self._residual_roi(models, i, bg, fr, r0 + pi, c0 + pj)

    def _residual_roi(self, models, i, bg, fr, r, c):
        """The ROI centred at (r, c) of frame ``fr`` (moved inside the frame) with group
        i's light (its fit ``models``, background ``bg``) taken away where it overlaps
        the group's box: (row, col, ROI in photons)."""
        _, r0, c0, hh, ww = models.boxes[i]
        mu = models.model[i]
        half = self.roi // 2
        r = int(np.clip(r, half, self.h - half - 1))
        c = int(np.clip(c, half, self.w - half - 1))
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


def _quiet_starts(res: FitResult, spots, photons, roi):
    """Candidates that the single-emitter fit left unfitted for want of signal above
    their ROI's rim (BAD_INPUT with every pixel finite: in a crowded frame the rim holds
    the neighbours' light), given a start for a group fit: x, y at the candidate, d 0,
    bg the median of the fitted emitters' (or the rim's), N the ROI's photons above that
    (at least 100). Returns the fits with those starts and the mask (n,) of them."""
    quiet = np.zeros(res.x_nm.size, bool)
    bad = np.flatnonzero(res.status == FitStatus.BAD_INPUT)
    if not bad.size:
        return res, quiet
    fitted = res.status <= FitStatus.HIT_BOUND
    half = roi // 2
    bg = float(np.median(res.background[fitted])) if fitted.any() else None
    photons_start = res.photons.copy()
    background = res.background.copy()
    for i in bad:
        r, c = spots["rows"][i], spots["cols"][i]
        px = photons(int(spots["local"][i]), r - half, r + half + 1, c - half, c + half + 1)
        if not np.isfinite(px).all():
            continue
        quiet[i] = True
        background[i] = float(np.median(rim(px))) if bg is None else bg
        photons_start[i] = max(float(px.sum()) - background[i] * px.size, 100.0)
    res = FitResult(**{**res.__dict__, "photons": photons_start, "background": background})
    return res, quiet


def _excess_deviance(data, model) -> float:
    """Poisson deviance of ``data`` (counts) under ``model`` (μ) less its pixel count
    (roughly its expectation), over the pixels where both are finite."""
    ok = np.isfinite(data) & np.isfinite(model) & (model > 0)
    return float(deviance(data[ok], model[ok]) - ok.sum())


def _rows(res, spots, orient_free, idx=slice(None)) -> np.ndarray:
    """(k, 8) parameter rows of fits ``res`` (rows ``idx``) of candidates ``spots``."""
    th = res.theta if orient_free else spots["theta"]
    ph = res.phi if orient_free else spots["phi"]
    cols = {X: res.x_nm, Y: res.y_nm, D: res.d_nm, PHOTONS: res.photons,
            BACKGROUND: res.background, THETA: th, PHI: ph, GAMMA: res.gamma}
    return np.stack([cols[q][idx] for q in range(len(cols))], axis=1)
