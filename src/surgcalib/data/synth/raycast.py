"""Ray casting of convex solids (intersections of half-spaces and cylinders).

This is the twin's image formation for the instruments: exact ray/solid intersections at each pixel
centre, independent of the Gaussian-splatting renderer the calibration fits (no inverse crime). A solid
is convex, given in its part frame by planes ``n·p <= c`` and infinite cylinders ``dist(p, axis) <= r``;
non-convex parts are unions of such solids. Frames: ``docs/conventions.md``.

Two implementations with the same results: vectorised numpy (:func:`cast_grid_numpy`, the reference the
tests trust) and a compiled numba kernel (:func:`cast_grid`, the default, ~10x faster on one core).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from surgcalib.data.synth.camera import RayGrid

_EPS = 1e-12


@dataclass(frozen=True)
class Cylinder:
    """Infinite cylinder along local axis ``axis`` (0, 1, 2) through ``centre`` (the two other coords)."""

    axis: int
    radius: float
    centre: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Convex:
    """A convex solid in its part frame (metres).

    Attributes:
        planes: ``[P, 4]`` rows ``(nx, ny, nz, c)``: inside where ``n·p <= c``.
        cylinders: inside where within every cylinder.
        lo, hi: ``[3]`` a box that contains the solid (for culling).
        material: index into the scene's material table.
    """

    planes: np.ndarray
    cylinders: tuple[Cylinder, ...] = field(default_factory=tuple)
    lo: np.ndarray = field(default_factory=lambda: -np.ones(3))
    hi: np.ndarray = field(default_factory=lambda: np.ones(3))
    material: int = 0


def box_planes(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> list[list[float]]:
    """The six planes of an axis-aligned box."""
    rows = []
    for k in range(3):
        n = [0.0, 0.0, 0.0]
        n[k] = 1.0
        rows.append(n + [hi[k]])
        n = [0.0, 0.0, 0.0]
        n[k] = -1.0
        rows.append(n + [-lo[k]])
    return rows


def convex(lo, hi, extra_planes=(), cylinders=(), material: int = 0) -> Convex:
    """A box ``[lo, hi]`` cut by ``extra_planes`` (rows ``(n, c)``) and ``cylinders``."""
    planes = np.array(box_planes(lo, hi) + [list(p) for p in extra_planes], dtype=np.float64)
    planes /= np.linalg.norm(planes[:, :3], axis=1, keepdims=True)  # unit normals (same half-spaces)
    return Convex(planes=planes, cylinders=tuple(cylinders), lo=np.asarray(lo, float), hi=np.asarray(hi, float),
                  material=material)


def intersect(solid: Convex, T: np.ndarray, origin: np.ndarray, dirs: np.ndarray):
    """Entry of rays into one solid.

    Args:
        solid: the solid in its part frame.
        T: ``[4, 4]`` ``T_left_part``.
        origin: ``[3]`` or ``[M, 3]`` ray origins (left frame).
        dirs: ``[M, 3]`` ray directions (left frame, any length; ``t`` is in units of it).

    Returns:
        ``(t [M], hit [M] bool, normal [M, 3])``: entry parameter, whether the ray enters in front of its
        origin, outward unit normal at the entry (left frame; meaningful where ``hit``).
    """
    R, p = T[:3, :3], T[:3, 3]
    o = (np.asarray(origin) - p) @ R  # R.T (o - p)
    d = dirs @ R
    o = np.broadcast_to(o, (d.shape[0], 3))
    t_in, t_out, which, ok = _clip_planes(solid.planes, o, d)
    for ci, cyl in enumerate(solid.cylinders):
        _clip_cylinder(cyl, len(solid.planes) + ci, o, d, t_in, t_out, which, ok)
    hit = ok & (t_in < t_out) & (t_in > 0)
    normal = np.zeros((d.shape[0], 3))
    idx = np.flatnonzero(hit)
    if len(idx):
        normal[idx] = _local_normals(solid, which[idx], o[idx] + t_in[idx, None] * d[idx]) @ R.T
    return t_in, hit, normal


def _clip_planes(planes: np.ndarray, o: np.ndarray, d: np.ndarray):
    """Clip rays ``o + t d`` (part frame) by the half-spaces: ``(t_in, t_out, which, ok)`` per ray,
    ``which`` the plane that gave the entry (-1: none), ``ok`` False where a parallel ray lies outside."""
    M = d.shape[0]
    t_in = np.full(M, -np.inf)
    t_out = np.full(M, np.inf)
    which = np.full(M, -1, dtype=np.int64)
    n_loc = planes[:, :3]
    a = d @ n_loc.T  # [M, P]
    b = planes[:, 3][None, :] - o @ n_loc.T
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = b / a
    ok = np.ones(M, dtype=bool)
    for k in range(len(planes)):
        ak, bk, tk = a[:, k], b[:, k], tt[:, k]
        par = np.abs(ak) < _EPS
        ok &= ~(par & (bk < 0))
        ent = (ak < -_EPS) & (tk > t_in)
        t_in = np.where(ent, tk, t_in)
        which = np.where(ent, k, which)
        ex = ak > _EPS
        t_out = np.where(ex & (tk < t_out), tk, t_out)
    return t_in, t_out, which, ok


def _clip_cylinder(cyl: Cylinder, index: int, o: np.ndarray, d: np.ndarray, t_in: np.ndarray, t_out: np.ndarray,
                   which: np.ndarray, ok: np.ndarray) -> None:
    """Clip the rays' ``(t_in, t_out)`` by one cylinder in place, ``which = index`` where it gives the entry."""
    i, j = _cross_axes(cyl)
    oi, oj = o[:, i] - cyl.centre[0], o[:, j] - cyl.centre[1]
    di, dj = d[:, i], d[:, j]
    A = di * di + dj * dj
    B = 2.0 * (oi * di + oj * dj)
    C = oi * oi + oj * oj - cyl.radius**2
    disc = B * B - 4.0 * A * C
    par = A < _EPS
    ok &= ~(par & (C > 0))
    ok &= par | (disc >= 0)
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.where(par, -np.inf, (-B - sq) / (2.0 * A))
        t1 = np.where(par, np.inf, (-B + sq) / (2.0 * A))
    ent = t0 > t_in
    t_in[ent] = t0[ent]
    which[ent] = index
    np.minimum(t_out, t1, out=t_out)


def _cross_axes(cyl: Cylinder) -> tuple[int, int]:
    """The two local axes across a cylinder's axis."""
    i, j = [k for k in range(3) if k != cyl.axis]
    return i, j


def _local_normals(solid: Convex, which: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Outward unit normals (part frame) at entry points ``q`` given by constraint ``which``."""
    nP = len(solid.planes)
    nl = np.zeros((len(which), 3))
    pl = which < nP
    nl[pl] = solid.planes[which[pl], :3]
    for ci, cyl in enumerate(solid.cylinders):
        sel = which == nP + ci
        if sel.any():
            i, j = _cross_axes(cyl)
            nl[sel, i] = (q[sel, i] - cyl.centre[0]) / cyl.radius
            nl[sel, j] = (q[sel, j] - cyl.centre[1]) / cyl.radius
    return nl


def _corners(solid: Convex) -> np.ndarray:
    lo, hi = solid.lo, solid.hi
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _window(solid: Convex, T: np.ndarray, grid: RayGrid) -> tuple[slice, slice] | None:
    """Pixel rectangle that can see ``solid`` (None: none can); the whole image if it reaches behind."""
    H, W = grid.xn.shape
    c = _corners(solid) @ T[:3, :3].T + T[:3, 3]
    c = c @ grid.R_view_left.T + grid.t_view_left
    if (c[:, 2] <= 1e-4).any():
        if (c[:, 2] <= 1e-4).all():
            return None
        return slice(0, H), slice(0, W)
    x, y = c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]
    cols = np.flatnonzero((grid.col_x[:, 1] >= x.min()) & (grid.col_x[:, 0] <= x.max()))
    rows = np.flatnonzero((grid.row_y[:, 1] >= y.min()) & (grid.row_y[:, 0] <= y.max()))
    if len(cols) == 0 or len(rows) == 0:
        return None
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


@dataclass
class HitBuffer:
    """Nearest hits of one camera's pixels.

    Attributes:
        depth: ``[H, W]`` ray parameter (the view's z depth, m), ``inf`` where nothing was hit.
        solid: ``[H, W]`` index into the cast list of solids, -1 for none.
        normal: ``[H, W, 3]`` outward unit normal (left frame).
    """

    depth: np.ndarray
    solid: np.ndarray
    normal: np.ndarray


def cast_grid_numpy(solids: list[tuple[Convex, np.ndarray]], grid: RayGrid) -> HitBuffer:
    """Nearest hit among ``solids`` (each with its ``T_left_part``) for every pixel of ``grid`` (numpy)."""
    H, W = grid.xn.shape
    buf = HitBuffer(depth=np.full((H, W), np.inf), solid=np.full((H, W), -1, dtype=np.int32),
                    normal=np.zeros((H, W, 3)))
    for s, (solid, T) in enumerate(solids):
        win = _window(solid, T, grid)
        if win is None:
            continue
        dirs = grid.dirs[win].reshape(-1, 3)
        t, hit, n = intersect(solid, T, grid.origin, dirs)
        depth = buf.depth[win].reshape(-1)
        closer = hit & (t < depth)
        if not closer.any():
            continue
        depth[closer] = t[closer]
        sol = buf.solid[win].reshape(-1)
        sol[closer] = s
        nrm = buf.normal[win].reshape(-1, 3)
        nrm[closer] = n[closer]
        buf.depth[win] = depth.reshape(buf.depth[win].shape)
        buf.solid[win] = sol.reshape(buf.solid[win].shape)
        buf.normal[win] = nrm.reshape(buf.normal[win].shape)
    return buf


def cast_rays_numpy(solids: list[tuple[Convex, np.ndarray]], origin: np.ndarray, dirs: np.ndarray):
    """Nearest hit ``(t [M], solid [M])`` of arbitrary rays (``t = inf``, ``solid = -1`` where none)."""
    M = len(dirs)
    best = np.full(M, np.inf)
    which = np.full(M, -1, dtype=np.int64)
    for s, (solid, T) in enumerate(solids):
        t, hit, _ = intersect(solid, T, origin, dirs)
        closer = hit & (t < best)
        best[closer] = t[closer]
        which[closer] = s
    return best, which


# ------------------------------------------------------------------------------------------ numba path
_MAXP, _MAXC = 12, 3


def _pack(solids: list[tuple[Convex, np.ndarray]], grid: RayGrid | None):
    """Solids as flat arrays for the kernels; windows ``[S, 4]`` (row0, row1, col0, col1) when ``grid``."""
    S = len(solids)
    R = np.zeros((S, 3, 3))
    p = np.zeros((S, 3))
    planes = np.zeros((S, _MAXP, 4))
    npl = np.zeros(S, np.int64)
    cyl = np.zeros((S, _MAXC, 4))  # axis, centre_i, centre_j, radius
    ncy = np.zeros(S, np.int64)
    win = np.zeros((S, 4), np.int64)
    for s, (solid, T) in enumerate(solids):
        R[s], p[s] = T[:3, :3], T[:3, 3]
        k = len(solid.planes)
        if k > _MAXP or len(solid.cylinders) > _MAXC:
            raise ValueError(f"solid {s}: at most {_MAXP} planes and {_MAXC} cylinders")
        planes[s, :k], npl[s] = solid.planes, k
        for c, cy in enumerate(solid.cylinders):
            cyl[s, c] = (cy.axis, cy.centre[0], cy.centre[1], cy.radius)
        ncy[s] = len(solid.cylinders)
        if grid is not None:
            w = _window(solid, T, grid)
            if w is not None:
                win[s] = (w[0].start, w[0].stop, w[1].start, w[1].stop)
    return R, p, planes, npl, cyl, ncy, win


@numba.njit(cache=True, inline="always")
def _hit1(o, d, planes, npl, cyl, ncy):
    """Entry ``(t, constraint)`` of one local-frame ray into one solid; ``(inf, -1)`` if missed."""
    t_in, t_out, which = -np.inf, np.inf, -1
    for k in range(npl):
        a = planes[k, 0] * d[0] + planes[k, 1] * d[1] + planes[k, 2] * d[2]
        b = planes[k, 3] - (planes[k, 0] * o[0] + planes[k, 1] * o[1] + planes[k, 2] * o[2])
        if abs(a) < _EPS:
            if b < 0:
                return np.inf, -1
        elif a < 0:
            t = b / a
            if t > t_in:
                t_in, which = t, k
        else:
            t = b / a
            if t < t_out:
                t_out = t
        if t_in >= t_out or t_out <= 0:
            return np.inf, -1
    for c in range(ncy):
        ax = int(cyl[c, 0])
        i = 1 if ax == 0 else 0
        j = 1 if ax == 2 else 2
        oi, oj = o[i] - cyl[c, 1], o[j] - cyl[c, 2]
        A = d[i] * d[i] + d[j] * d[j]
        B = 2.0 * (oi * d[i] + oj * d[j])
        C = oi * oi + oj * oj - cyl[c, 3] * cyl[c, 3]
        if A < _EPS:
            if C > 0:
                return np.inf, -1
            continue
        disc = B * B - 4.0 * A * C
        if disc < 0:
            return np.inf, -1
        sq = np.sqrt(disc)
        t0 = (-B - sq) / (2.0 * A)
        t1 = (-B + sq) / (2.0 * A)
        if t0 > t_in:
            t_in, which = t0, npl + c
        if t1 < t_out:
            t_out = t1
        if t_in >= t_out or t_out <= 0:
            return np.inf, -1
    if t_in <= 0:
        return np.inf, -1
    return t_in, which


@numba.njit(cache=True, inline="always")
def _normal1(o, d, t, which, planes, npl, cyl):
    n = np.zeros(3)
    if which < npl:
        n[0], n[1], n[2] = planes[which, 0], planes[which, 1], planes[which, 2]
    else:
        c = which - npl
        ax = int(cyl[c, 0])
        i = 1 if ax == 0 else 0
        j = 1 if ax == 2 else 2
        n[i] = (o[i] + t * d[i] - cyl[c, 1]) / cyl[c, 3]
        n[j] = (o[j] + t * d[j] - cyl[c, 2]) / cyl[c, 3]
    return n


@numba.njit(cache=True, nogil=True)
def _cast_grid_kernel(dirs, origin, R, p, planes, npl, cyl, ncy, win, depth, sid, normal):
    o = np.zeros(3)
    d = np.zeros(3)
    for s in range(R.shape[0]):
        for k in range(3):
            o[k] = R[s, 0, k] * (origin[0] - p[s, 0]) + R[s, 1, k] * (origin[1] - p[s, 1]) + R[s, 2, k] * (origin[2] - p[s, 2])
        for v in range(win[s, 0], win[s, 1]):
            for u in range(win[s, 2], win[s, 3]):
                for k in range(3):
                    d[k] = R[s, 0, k] * dirs[v, u, 0] + R[s, 1, k] * dirs[v, u, 1] + R[s, 2, k] * dirs[v, u, 2]
                t, which = _hit1(o, d, planes[s], npl[s], cyl[s], ncy[s])
                if which >= 0 and t < depth[v, u]:
                    depth[v, u] = t
                    sid[v, u] = s
                    nl = _normal1(o, d, t, which, planes[s], npl[s], cyl[s])
                    for k in range(3):
                        normal[v, u, k] = R[s, k, 0] * nl[0] + R[s, k, 1] * nl[1] + R[s, k, 2] * nl[2]


@numba.njit(cache=True, nogil=True)
def _cast_rays_kernel(dirs, origin, R, p, planes, npl, cyl, ncy, best, which_solid):
    o = np.zeros(3)
    d = np.zeros(3)
    for s in range(R.shape[0]):
        for k in range(3):
            o[k] = R[s, 0, k] * (origin[0] - p[s, 0]) + R[s, 1, k] * (origin[1] - p[s, 1]) + R[s, 2, k] * (origin[2] - p[s, 2])
        for m in range(dirs.shape[0]):
            for k in range(3):
                d[k] = R[s, 0, k] * dirs[m, 0] + R[s, 1, k] * dirs[m, 1] + R[s, 2, k] * dirs[m, 2]
            t, which = _hit1(o, d, planes[s], npl[s], cyl[s], ncy[s])
            if which >= 0 and t < best[m]:
                best[m] = t
                which_solid[m] = s


def cast_grid(solids: list[tuple[Convex, np.ndarray]], grid: RayGrid) -> HitBuffer:
    """Nearest hit among ``solids`` (each with its ``T_left_part``) for every pixel of ``grid`` (numba)."""
    H, W = grid.xn.shape
    buf = HitBuffer(depth=np.full((H, W), np.inf), solid=np.full((H, W), -1, dtype=np.int32),
                    normal=np.zeros((H, W, 3)))
    if not solids:
        return buf
    R, p, planes, npl, cyl, ncy, win = _pack(solids, grid)
    _cast_grid_kernel(grid.dirs, np.asarray(grid.origin, float), R, p, planes, npl, cyl, ncy, win,
                      buf.depth, buf.solid, buf.normal)
    return buf


def cast_rays(solids: list[tuple[Convex, np.ndarray]], origin: np.ndarray, dirs: np.ndarray):
    """Nearest hit ``(t [M], solid [M])`` of arbitrary rays from ``origin`` (numba; see :func:`cast_rays_numpy`)."""
    M = len(dirs)
    best = np.full(M, np.inf)
    which = np.full(M, -1, dtype=np.int64)
    if solids and M:
        R, p, planes, npl, cyl, ncy, _ = _pack(solids, None)
        _cast_rays_kernel(np.ascontiguousarray(dirs, dtype=np.float64), np.asarray(origin, float), R, p, planes,
                          npl, cyl, ncy, best, which)
    return best, which
