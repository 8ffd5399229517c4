"""Modified (Craig) Denavit-Hartenberg chains in torch: batched, differentiable w.r.t. the joints.

Link ``i`` maps frame ``i`` into frame ``i-1``::

    T_{i-1,i} = Rx(alpha) · Tx(A) · Rz(theta) · Tz(D)

A revolute joint adds ``offset + q`` to ``theta``; a prismatic joint adds ``offset + q`` to ``D``.
This is the dVRK's ``"convention": "modified"`` (``../shared/docs/dvrk-kinematics.md``). Frame names and
the ``T_a_b`` rule are in ``docs/conventions.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch

from surgcalib.errors import ShapeError, SurgcalibError

JointType = Literal["revolute", "prismatic"]


@dataclass(frozen=True)
class DHJoint:
    """One modified-DH link and its joint.

    Attributes:
        name: joint name as in the dVRK config (``"yaw"``, ``"insertion"``, ...).
        type: ``"revolute"`` (q in rad, added to theta) or ``"prismatic"`` (q in m, added to D).
        alpha: twist about the previous x axis (rad).
        A: length along the previous x axis (m).
        theta: constant rotation about the new z axis (rad), before offset and q.
        D: constant translation along the new z axis (m), before offset and q.
        offset: joint offset added to q (rad or m).
        qmin: lower joint limit (rad or m).
        qmax: upper joint limit (rad or m).
    """

    name: str
    type: JointType
    alpha: float
    A: float
    theta: float
    D: float
    offset: float = 0.0
    qmin: float = -float("inf")
    qmax: float = float("inf")

    def __post_init__(self) -> None:
        if self.type not in ("revolute", "prismatic"):
            raise SurgcalibError(
                f"DH joint {self.name!r}: type must be 'revolute' or 'prismatic', got {self.type!r}"
            )
        if not self.qmin <= self.qmax:
            raise SurgcalibError(
                f"DH joint {self.name!r}: qmin ({self.qmin}) must not exceed qmax ({self.qmax})"
            )


def dh_link_transform(
    alpha: torch.Tensor, A: torch.Tensor, theta: torch.Tensor, D: torch.Tensor
) -> torch.Tensor:
    """``Rx(alpha) · Tx(A) · Rz(theta) · Tz(D)`` written out in closed form.

    Args:
        alpha, A, theta, D: broadcastable tensors ``[...]`` (rad, m, rad, m).

    Returns:
        ``[..., 4, 4]`` transforms ``T_{i-1,i}`` (conventions: ``docs/conventions.md``).
    """
    alpha, A, theta, D = torch.broadcast_tensors(alpha, A, theta, D)
    ca, sa = torch.cos(alpha), torch.sin(alpha)
    ct, st = torch.cos(theta), torch.sin(theta)
    zero = torch.zeros_like(theta)
    one = torch.ones_like(theta)
    rows = (
        (ct, -st, zero, A),
        (st * ca, ct * ca, -sa, -sa * D),
        (st * sa, ct * sa, ca, ca * D),
        (zero, zero, zero, one),
    )
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


class DHChain:
    """A serial chain of modified-DH links.

    Args:
        joints: the links in order from the base.

    Example:
        >>> chain = DHChain([DHJoint("z", "prismatic", 0.0, 0.0, 0.0, 0.0)])
        >>> chain.forward([0.1])[-1, 2, 3].item()  # lists become float64
        0.1
    """

    def __init__(self, joints: Sequence[DHJoint]) -> None:
        self.joints: tuple[DHJoint, ...] = tuple(joints)
        if not self.joints:
            raise SurgcalibError("a DH chain needs at least one joint")
        self._alpha = torch.tensor([j.alpha for j in self.joints], dtype=torch.float64)
        self._A = torch.tensor([j.A for j in self.joints], dtype=torch.float64)
        self._theta = torch.tensor([j.theta for j in self.joints], dtype=torch.float64)
        self._D = torch.tensor([j.D for j in self.joints], dtype=torch.float64)
        self._offset = torch.tensor([j.offset for j in self.joints], dtype=torch.float64)
        self._revolute = torch.tensor([j.type == "revolute" for j in self.joints])
        self.qmin = torch.tensor([j.qmin for j in self.joints], dtype=torch.float64)  # [n]
        self.qmax = torch.tensor([j.qmax for j in self.joints], dtype=torch.float64)  # [n]

    @property
    def n_joints(self) -> int:
        """Number of joints ``n``."""
        return len(self.joints)

    @property
    def names(self) -> tuple[str, ...]:
        """Joint names in chain order."""
        return tuple(j.name for j in self.joints)

    def __len__(self) -> int:
        return self.n_joints

    def __repr__(self) -> str:
        return f"DHChain({', '.join(self.names)})"

    def __add__(self, other: DHChain) -> DHChain:
        """The chain of ``self`` followed by ``other`` (e.g. PSM arm + tool)."""
        return DHChain(self.joints + other.joints)

    def check_q(self, q: torch.Tensor | Sequence[float], what: str = "q") -> torch.Tensor:
        """Validate and convert joint values to a floating tensor ``[..., n]``.

        Tensors keep their floating dtype and device; lists, numpy arrays and integer tensors become
        float64.

        Raises:
            ShapeError: when the last dimension is not ``n``.
            SurgcalibError: when ``q`` holds NaN or infinity.
        """
        if not isinstance(q, torch.Tensor):
            q = torch.as_tensor(q, dtype=torch.float64)  # lists / numpy arrays: float64
        if not q.is_floating_point():
            q = q.to(torch.float64)
        if q.ndim == 0 or q.shape[-1] != self.n_joints:
            raise ShapeError(
                f"{what}: expected shape [..., {self.n_joints}] for joints {self.names}, "
                f"got {tuple(q.shape)}"
            )
        if not bool(torch.isfinite(q).all()):
            raise SurgcalibError(f"{what}: joint values must be finite, got NaN or inf")
        return q

    def within_limits(self, q: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        """Boolean ``[..., n]``: each joint value within ``[qmin - tol, qmax + tol]``."""
        q = self.check_q(q)
        qmin, qmax = self.qmin.to(q), self.qmax.to(q)
        return (q >= qmin - tol) & (q <= qmax + tol)

    def check_limits(self, q: torch.Tensor, tol: float = 1e-9) -> None:
        """Raise naming the first joint outside its limits (``tol`` in rad or m)."""
        q = self.check_q(q)
        ok = self.within_limits(q, tol)
        if bool(ok.all()):
            return
        bad = (~ok).reshape(-1, self.n_joints).any(dim=0)
        i = int(torch.nonzero(bad)[0])
        vals = q.reshape(-1, self.n_joints)[:, i]
        j = self.joints[i]
        raise SurgcalibError(
            f"joint {i + 1} ({j.name}) outside its limits [{j.qmin}, {j.qmax}]: "
            f"got values in [{float(vals.min())}, {float(vals.max())}]"
        )

    def links(self, q: torch.Tensor) -> torch.Tensor:
        """Per-link transforms ``T_{i-1,i}(q_i)``.

        Args:
            q: joint values ``[..., n]`` (rad / m).

        Returns:
            ``[..., n, 4, 4]``.
        """
        q = self.check_q(q)
        like = dict(dtype=q.dtype, device=q.device)
        revolute = self._revolute.to(q.device)
        qo = q + self._offset.to(**like)
        theta = torch.where(revolute, self._theta.to(**like) + qo, self._theta.to(**like))
        D = torch.where(revolute, self._D.to(**like), self._D.to(**like) + qo)
        return dh_link_transform(self._alpha.to(**like), self._A.to(**like), theta, D)

    def forward(
        self,
        q: torch.Tensor | Sequence[float],
        check_limits: bool = False,
        base: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Pose of every frame of the chain.

        Args:
            q: joint values ``[..., n]`` (rad for revolute, m for prismatic).
            check_limits: raise if any joint is outside ``[qmin, qmax]``.
            base: optional ``[..., 4, 4]`` pose of frame 0 in the output frame (default identity).

        Returns:
            ``[..., n+1, 4, 4]``: ``T_0_i`` for ``i = 0..n`` (``T_base_i`` when ``base`` is given);
            frame 0 is the identity. Conventions: ``docs/conventions.md``.
        """
        q = self.check_q(q)
        if check_limits:
            self.check_limits(q)
        links = self.links(q)
        batch = q.shape[:-1]
        if base is None:
            T = torch.eye(4, dtype=q.dtype, device=q.device).expand(*batch, 4, 4)
        else:
            base = torch.as_tensor(base, dtype=q.dtype, device=q.device)
            if base.shape[-2:] != (4, 4):
                raise ShapeError(f"base: expected [..., 4, 4], got {tuple(base.shape)}")
            T = base.expand(*torch.broadcast_shapes(base.shape[:-2], batch), 4, 4)
        frames = [T]
        for i in range(self.n_joints):
            T = T @ links[..., i, :, :]
            frames.append(T)
        return torch.stack(frames, dim=-3)

    __call__ = forward
