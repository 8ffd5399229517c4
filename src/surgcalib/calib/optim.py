"""The two per-frame optimisers: a vectorised Adam and a batched Levenberg-Marquardt step.

Both keep one state row per frame, so a batch updates only its own frames and phase 2 can stop frames
independently (no Python loop over frames inside a step).

- :class:`FrameAdam`: Adam (Kingma & Ba) with per-parameter-group learning rates and per-frame step
  counts, on gradients of :meth:`ArmProblem.losses`.
- :func:`lm_step`: one Levenberg-Marquardt step on :meth:`ArmProblem.residuals` with a forward
  finite-difference Jacobian (9 extra renders per frame, batched into one call), damping
  ``μ · diag(JᵀJ)``, accepted per frame only where the squared residual decreases.
"""

from __future__ import annotations

import numpy as np
import torch

from surgcalib.calib.problem import N_PARAMS, ArmProblem


class FrameAdam:
    """Adam over ``x [N, 9]`` with per-frame state.

    Args:
        n: number of frames; ``lr``: ``[9]`` learning rate per parameter.
    """

    def __init__(self, n: int, lr: torch.Tensor, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.m = torch.zeros(n, N_PARAMS, dtype=torch.float64)
        self.v = torch.zeros(n, N_PARAMS, dtype=torch.float64)
        self.t = torch.zeros(n, dtype=torch.float64)
        self.lr, self.betas, self.eps = lr.to(torch.float64), betas, eps

    @classmethod
    def for_config(cls, n: int, cfg) -> FrameAdam:
        """Adam for ``n`` frames with the learning rates of an :class:`~surgcalib.calib.config.OptimConfig`."""
        lr = torch.tensor([cfg.lr_trans] * 3 + [cfg.lr_rot] * 3 + [cfg.lr_joint] * 3)
        return cls(n, lr)

    def step(self, x: torch.Tensor, idx: torch.Tensor, grad: torch.Tensor) -> None:
        """Update ``x[idx]`` in place from ``grad [B, 9]``."""
        b1, b2 = self.betas
        grad = torch.nan_to_num(grad)
        self.t[idx] += 1
        self.m[idx] = b1 * self.m[idx] + (1 - b1) * grad
        self.v[idx] = b2 * self.v[idx] + (1 - b2) * grad * grad
        t = self.t[idx][:, None]
        m_hat = self.m[idx] / (1 - b1 ** t)
        v_hat = self.v[idx] / (1 - b2 ** t)
        x[idx] = x[idx] - self.lr * m_hat / (v_hat.sqrt() + self.eps)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"m": self.m, "v": self.v, "t": self.t}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.m, self.v, self.t = state["m"].clone(), state["v"].clone(), state["t"].clone()


def adam_step(problem: ArmProblem, adam: FrameAdam, x: torch.Tensor, idx: torch.Tensor,
              p_rcm: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """One Adam step on frames ``idx``; returns the loss terms ``[B]`` *before* the step."""
    xb = x[idx].clone().requires_grad_(True)
    terms = problem.losses(idx, xb, p_rcm)
    terms["total"].sum().backward()
    adam.step(x, idx, xb.grad)
    return {k: v.detach() for k, v in terms.items()}


def lm_step(problem: ArmProblem, x: torch.Tensor, idx: torch.Tensor, mu: torch.Tensor,
            fd_step: tuple[float, float, float], p_rcm: torch.Tensor | None = None) -> torch.Tensor:
    """One Levenberg-Marquardt step on frames ``idx``, updating ``x[idx]`` and ``mu[idx]`` in place.

    Returns:
        ``[B]`` the squared-residual cost after the step (the old cost where the step was rejected).
    """
    xb = x[idx]
    b = xb.shape[0]
    r0, order = problem.residuals(idx, xb, p_rcm)
    h = torch.tensor([fd_step[0]] * 3 + [fd_step[1]] * 3 + [fd_step[2]] * 3, dtype=x.dtype)
    xp = xb[:, None, :] + torch.diag(h)[None]  # [B, 9, 9]
    rp, _ = problem.residuals(idx.repeat_interleave(N_PARAMS), xp.reshape(-1, N_PARAMS), p_rcm,
                              tip_order=order.repeat_interleave(N_PARAMS))
    J = (rp.reshape(b, N_PARAMS, -1) - r0[:, None]) / h[None, :, None]  # [B, 9, R]
    JtJ = J @ J.transpose(1, 2)
    Jtr = (J @ r0[:, :, None]).squeeze(-1)
    damp = mu[idx][:, None] * torch.diagonal(JtJ, dim1=1, dim2=2).clamp_min(1e-9)
    A = JtJ + torch.diag_embed(damp)
    delta = -torch.linalg.solve(A, Jtr[:, :, None]).squeeze(-1)
    x_new = xb + delta
    r1, _ = problem.residuals(idx, x_new, p_rcm, tip_order=order)
    c0, c1 = r0.square().sum(1), r1.square().sum(1)
    better = c1 < c0
    x[idx] = torch.where(better[:, None], x_new, xb)
    mu[idx] = torch.where(better, mu[idx] / 3, mu[idx] * 4).clamp(1e-6, 1e4)
    return torch.where(better, c1, c0)


def batches(indices: np.ndarray, size: int) -> list[torch.Tensor]:
    """Split frame positions into consecutive batches of at most ``size``."""
    return [torch.as_tensor(indices[i:i + size]) for i in range(0, len(indices), size)]
