"""Rigid transforms: SE(3)/SO(3) maps, rotation parametrisations and quaternion conversions.

Conventions (docs/conventions.md): ``T_a_b`` is a ``[..., 4, 4]`` homogeneous matrix mapping frame-b
coordinates into frame a (``p_a = T_a_b @ p_b``, column vectors); points are ``[..., N, 3]``;
quaternions are ordered (x, y, z, w); se(3) tangent vectors are ``xi = (rho, omega)`` (translation part
first). roma does the rotation maths underneath; this module is the project's thin, shape-checked
front end. Every function is batched over leading dims, differentiable, and keeps the dtype and
device of its inputs; numpy arrays are accepted too (numpy in, numpy out).
"""

from __future__ import annotations

import roma
import torch

from surgcalib.errors import SurgcalibError
from surgcalib.geometry._checks import check_shape, numpy_interop

__all__ = [
    "make_T",
    "invert",
    "transform_points",
    "so3_exp",
    "so3_log",
    "se3_exp",
    "se3_log",
    "hat",
    "rot6d_to_matrix",
    "matrix_to_rot6d",
    "quat_to_matrix",
    "matrix_to_quat",
    "rotation_angle",
]


@numpy_interop
def make_T(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Assemble homogeneous transforms from rotations and translations.

    Args:
        R: rotation blocks ``R_a_b``.  # [..., 3, 3]
        t: translations (origin of b in a).  # [..., 3]

    Returns:
        ``T_a_b`` with leading dims broadcast between ``R`` and ``t``.  # [..., 4, 4]

    Example:
        >>> T = make_T(torch.eye(3), torch.tensor([0.0, 0.0, 0.1]))
    """
    check_shape(R, "R", (3, 3))
    check_shape(t, "t", (3,))
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    top = torch.cat([R.expand(*batch, 3, 3), t.expand(*batch, 3).unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(*batch, 1, 4, dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


@numpy_interop
def invert(T: torch.Tensor) -> torch.Tensor:
    """Invert rigid transforms in closed form (``T_b_a`` from ``T_a_b``).

    Args:
        T: rigid transforms (the rotation block must be orthonormal).  # [..., 4, 4]

    Returns:
        The inverses.  # [..., 4, 4]
    """
    check_shape(T, "T", (4, 4))
    Rt = T[..., :3, :3].transpose(-1, -2)
    return make_T(Rt, -(Rt @ T[..., :3, 3:4]).squeeze(-1))


@numpy_interop
def transform_points(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Map points through transforms: ``p_a = T_a_b @ p_b``.

    Args:
        T: transforms ``T_a_b``.  # [..., 4, 4]
        p: points in frame b.  # [..., N, 3]

    Returns:
        Points in frame a; leading dims of ``T`` and ``p`` broadcast.  # [..., N, 3]
    """
    check_shape(T, "T", (4, 4))
    check_shape(p, "p", (None, 3))
    return p @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


@numpy_interop
def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrices ``[w]x`` with ``[w]x v = w x v``.

    Args:
        w: vectors.  # [..., 3]

    Returns:
        Skew matrices.  # [..., 3, 3]
    """
    check_shape(w, "w", (3,))
    zero = torch.zeros_like(w[..., 0])
    x, y, z = w.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*w.shape[:-1], 3, 3)


@numpy_interop
def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from axis-angle vectors (Rodrigues; roma underneath).

    Args:
        w: rotation vectors, angle in radians times the unit axis.  # [..., 3]

    Returns:
        Rotation matrices.  # [..., 3, 3]
    """
    check_shape(w, "w", (3,))
    return roma.rotvec_to_rotmat(w)


@numpy_interop
def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors of rotation matrices, angle in ``[0, pi]``.

    Args:
        R: rotation matrices.  # [..., 3, 3]

    Returns:
        Rotation vectors.  # [..., 3]
    """
    check_shape(R, "R", (3, 3))
    return roma.rotmat_to_rotvec(R)


# Below this squared angle the Jacobian coefficients use their Taylor series (3 terms: truncation
# < 1e-16 in float64); above it the closed forms lose at most ~eps in the assembled matrices.
_SMALL_ANGLE2 = 1e-4


def _se3_coeffs(theta2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``a = (1 - cos t)/t^2`` and ``b = (t - sin t)/t^3`` of the SO(3) left Jacobian."""
    small = theta2 < _SMALL_ANGLE2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2)
    h = 0.5 * t
    a = torch.where(small, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0,
                    0.5 * (torch.sin(h) / h) ** 2)  # half-angle form: no cancellation in float32
    b = torch.where(small, 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0,
                    (t - torch.sin(t)) / (t2 * t))
    return a, b


@numpy_interop
def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Rigid transforms from se(3) tangent vectors ``xi = (rho, omega)``.

    ``T = [[exp(omega), V(omega) rho], [0, 1]]`` with ``V`` the SO(3) left Jacobian, so ``rho`` is the
    translation only when ``omega = 0``.

    Args:
        xi: tangent vectors, translation part ``rho`` first.  # [..., 6]

    Returns:
        Rigid transforms.  # [..., 4, 4]
    """
    check_shape(xi, "xi", (6,))
    rho, omega = xi[..., :3], xi[..., 3:]
    W = hat(omega)
    a, b = _se3_coeffs((omega * omega).sum(-1))
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    V = eye + a[..., None, None] * W + b[..., None, None] * (W @ W)
    return make_T(so3_exp(omega), (V @ rho.unsqueeze(-1)).squeeze(-1))


@numpy_interop
def se3_log(T: torch.Tensor) -> torch.Tensor:
    """se(3) tangent vectors ``(rho, omega)`` of rigid transforms (inverse of :func:`se3_exp`).

    Args:
        T: rigid transforms.  # [..., 4, 4]

    Returns:
        Tangent vectors, translation part first.  # [..., 6]
    """
    check_shape(T, "T", (4, 4))
    omega = so3_log(T[..., :3, :3])
    W = hat(omega)
    theta2 = (omega * omega).sum(-1)
    # V^-1 = I - W/2 + c W^2 with c = (1 - (t/2) cot(t/2)) / t^2, finite up to t = pi.
    small = theta2 < _SMALL_ANGLE2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    half = 0.5 * torch.sqrt(t2)
    c = torch.where(small, 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0,
                    (1.0 - half * torch.cos(half) / torch.sin(half)) / t2)
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    V_inv = eye - 0.5 * W + c[..., None, None] * (W @ W)
    rho = (V_inv @ T[..., :3, 3:4]).squeeze(-1)
    return torch.cat([rho, omega], dim=-1)


@numpy_interop
def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from the 6D representation (Gram-Schmidt; roma underneath).

    Args:
        x: the first two columns of R, concatenated: ``(R[:, 0], R[:, 1])``.  # [..., 6]

    Returns:
        Rotation matrices.  # [..., 3, 3]
    """
    check_shape(x, "x", (6,))
    return roma.special_gramschmidt(torch.stack([x[..., :3], x[..., 3:]], dim=-1))


@numpy_interop
def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """6D representation of rotation matrices: first two columns, concatenated.

    Args:
        R: rotation matrices.  # [..., 3, 3]

    Returns:
        ``(R[:, 0], R[:, 1])``.  # [..., 6]
    """
    check_shape(R, "R", (3, 3))
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


@numpy_interop
def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from quaternions ordered (x, y, z, w); normalised first.

    Args:
        q: quaternions, any non-zero norm.  # [..., 4]

    Returns:
        Rotation matrices.  # [..., 3, 3]

    Raises:
        SurgcalibError: a quaternion has (near) zero norm.
    """
    check_shape(q, "q", (4,))
    norm = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    if bool((norm < 1e-12).any()):
        raise SurgcalibError("q: expected non-zero quaternions (x, y, z, w), got a zero-norm one")
    return roma.unitquat_to_rotmat(q / norm)


@numpy_interop
def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (x, y, z, w) of rotation matrices, sign chosen so that ``w >= 0``.

    Args:
        R: rotation matrices.  # [..., 3, 3]

    Returns:
        Unit quaternions with ``w >= 0``.  # [..., 4]
    """
    check_shape(R, "R", (3, 3))
    q = roma.rotmat_to_unitquat(R)
    return torch.where(q[..., 3:4] < 0, -q, q)


@numpy_interop
def rotation_angle(R: torch.Tensor, R_ref: torch.Tensor | None = None) -> torch.Tensor:
    """Rotation angle of ``R`` (or of ``R_ref^T R``, the geodesic distance), in ``[0, pi]`` radians.

    Computed as ``2 atan2(|q_xyz|, |q_w|)`` from the quaternion, accurate near 0 and near pi. Like any
    angle it is not differentiable at 0 (use ``(so3_log(R) ** 2).sum(-1)`` as a smooth loss there).

    Args:
        R: rotation matrices.  # [..., 3, 3]
        R_ref: optional reference rotations, broadcast against ``R``.  # [..., 3, 3]

    Returns:
        Angles in radians.  # [...]
    """
    check_shape(R, "R", (3, 3))
    if R_ref is not None:
        check_shape(R_ref, "R_ref", (3, 3))
        R = R_ref.transpose(-1, -2) @ R
    q = roma.rotmat_to_unitquat(R)
    return 2.0 * torch.atan2(torch.linalg.vector_norm(q[..., :3], dim=-1), q[..., 3].abs())
