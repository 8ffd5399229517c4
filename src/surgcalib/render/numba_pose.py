"""numba kernels of :func:`surgcalib.render.pose.pose_by_parts`: rigid per-part posing and its backward.

Forward: one Gaussian per parallel iteration. Backward: the gradients w.r.t. each part's ``R``, ``t``
and quaternion are sums over the part's Gaussians (``g_R = sum g_m m^T``, ``g_t = sum g_m``,
``g_q_part = sum (d(q_part * q) / d q_part)^T g_q``), reduced per chunk of Gaussians in float64
(no atomics), the chunks summed by the caller. Quaternions x, y, z, w, Hamilton product.
"""

from __future__ import annotations

import numba
import numpy as np

from surgcalib.render.numba_kernels import _jit


@_jit(parallel=True)
def pose_forward(R, t, q_part, means, quats, part, out_m, out_q):  # pragma: no cover - compiled
    """``out_m [B, N, 3]``, ``out_q [B, N, 4]`` from float64 ``R [B, P, 3, 3]``, ``t [B, P, 3]``,
    ``q_part [B, P, 4]`` and part-frame ``means [N, 3]``, ``quats [N, 4]``, ``part [N]``."""
    B, N = out_m.shape[0], out_m.shape[1]
    for k in numba.prange(B * N):
        b, n = k // N, k % N
        p = part[n]
        x, y, z = np.float64(means[n, 0]), np.float64(means[n, 1]), np.float64(means[n, 2])
        for i in range(3):
            out_m[b, n, i] = R[b, p, i, 0] * x + R[b, p, i, 1] * y + R[b, p, i, 2] * z + t[b, p, i]
        px, py, pz, pw = q_part[b, p, 0], q_part[b, p, 1], q_part[b, p, 2], q_part[b, p, 3]
        qx, qy, qz, qw = np.float64(quats[n, 0]), np.float64(quats[n, 1]), np.float64(quats[n, 2]), np.float64(quats[n, 3])
        out_q[b, n, 0] = pw * qx + px * qw + py * qz - pz * qy
        out_q[b, n, 1] = pw * qy - px * qz + py * qw + pz * qx
        out_q[b, n, 2] = pw * qz + px * qy - py * qx + pz * qw
        out_q[b, n, 3] = pw * qw - px * qx - py * qy - pz * qz


@_jit(parallel=True)
def pose_backward(means, quats, part, g_m, g_q, n_chunks, partial):  # pragma: no cover - compiled
    """Per-chunk sums ``partial [B, n_chunks, P, 16]`` (zeroed): ``g_R`` row major (9), ``g_t`` (3),
    ``g_q_part`` (4), from ``g_m [B, N, 3]``, ``g_q [B, N, 4]``."""
    B, N = g_m.shape[0], g_m.shape[1]
    for job in numba.prange(B * n_chunks):
        b, c = job // n_chunks, job % n_chunks
        n0, n1 = (c * N) // n_chunks, ((c + 1) * N) // n_chunks
        for n in range(n0, n1):
            p = part[n]
            x, y, z = np.float64(means[n, 0]), np.float64(means[n, 1]), np.float64(means[n, 2])
            g0, g1, g2 = np.float64(g_m[b, n, 0]), np.float64(g_m[b, n, 1]), np.float64(g_m[b, n, 2])
            partial[b, c, p, 0] += g0 * x
            partial[b, c, p, 1] += g0 * y
            partial[b, c, p, 2] += g0 * z
            partial[b, c, p, 3] += g1 * x
            partial[b, c, p, 4] += g1 * y
            partial[b, c, p, 5] += g1 * z
            partial[b, c, p, 6] += g2 * x
            partial[b, c, p, 7] += g2 * y
            partial[b, c, p, 8] += g2 * z
            partial[b, c, p, 9] += g0
            partial[b, c, p, 10] += g1
            partial[b, c, p, 11] += g2
            qx, qy, qz, qw = (np.float64(quats[n, 0]), np.float64(quats[n, 1]), np.float64(quats[n, 2]),
                              np.float64(quats[n, 3]))
            gx, gy, gz, gw = (np.float64(g_q[b, n, 0]), np.float64(g_q[b, n, 1]), np.float64(g_q[b, n, 2]),
                              np.float64(g_q[b, n, 3]))
            partial[b, c, p, 12] += gx * qw - gy * qz + gz * qy - gw * qx
            partial[b, c, p, 13] += gx * qz + gy * qw - gz * qx - gw * qy
            partial[b, c, p, 14] += -gx * qy + gy * qx + gz * qw - gw * qz
            partial[b, c, p, 15] += gx * qx + gy * qy + gz * qz + gw * qw
