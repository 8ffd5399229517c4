"""The per-pixel rules every backend follows (the same as gsplat's classic rasteriser).

- Projection: EWA splatting; the 3D covariance ``R S^2 R^T`` goes through the perspective Jacobian
  (evaluated at the mean clamped to ``FOV_MARGIN`` half-fields of view beyond the frame edges, as
  gsplat does) and a low-pass dilation
  ``EPS2D`` is added to the 2D covariance's diagonal.
- Per Gaussian i at pixel p: ``sigma = 0.5 d^T Sigma2d^-1 d`` with ``d = p - mean2d``,
  ``alpha_i = min(ALPHA_MAX, opacity_i * exp(-sigma))``; skipped when ``alpha_i < alpha_min`` or
  ``sigma > SIGMA_MAX`` (alpha below 4e-18: only matters when alpha_min is 0).
- Front-to-back compositing in increasing camera z of the centres, weight ``w_i = alpha_i T_i`` with
  ``T_i = prod_{j<i} (1 - alpha_j)``; the Gaussian that would bring the transmittance to
  ``transmittance_min`` or below is not composited and the pixel stops there.
- Order-free alpha (``mode="alpha"``): ``alpha = 1 - prod_i (1 - alpha_i)`` over every Gaussian
  passing the cut-offs above, with no transmittance stop (equal to the front-to-back alpha with
  ``transmittance_min = 0``); the product is floored at ``TRANSMITTANCE_FLOOR``. With the stop, the
  ordered alpha is ``1 - T_stop`` where ``T_stop (1 - alpha_next) <= transmittance_min``, so the two
  differ only at pixels whose transmittance reaches ``transmittance_min``, by at most
  ``T_stop <= transmittance_min / (1 - alpha_next)`` (< 0.1 with ``ALPHA_MAX`` 0.999, < 2e-3 when no
  Gaussian exceeds alpha 0.95).
- Extent: a Gaussian is binned to the pixels of the bounding box of the ellipse on which its alpha
  equals ``alpha_min``: half-widths ``t sqrt(Sigma2d_xx)``, ``t sqrt(Sigma2d_yy)`` with
  ``t = sqrt(2 min(ln(opacity / alpha_min), SIGMA_MAX))``. This only culls work: outside it alpha < alpha_min.
- Culling: centre z outside [near, far], opacity below alpha_min, box fully out of the frame.
"""

from __future__ import annotations

EPS2D = 0.3
"""Low-pass dilation added to the 2D covariance's diagonal (px^2); gsplat's ``eps2d``."""

ALPHA_MAX = 0.999
"""Largest alpha a single Gaussian may reach at a pixel."""

TRANSMITTANCE_MIN = 1e-4
"""Default stop: a pixel stops before the Gaussian that would bring T to this or below."""

ALPHA_MIN = 1e-3
"""Default per-pixel alpha cut-off. 1/255 (the usual one) leaves small pose-gradient components
up to ~90% off; 1e-3 brings them to a few percent (measured on instrument scenes)."""

SIGMA_MAX = 40.0
"""Largest Mahalanobis half-square ``sigma`` composited (``exp(-40)`` = 4e-18)."""

FOV_MARGIN = 0.3
"""The Jacobian is evaluated at the mean clamped to this many half-fields of view outside the frame."""

TRANSMITTANCE_FLOOR = 1e-30
"""Order-free alpha: the transmittance product is floored here (keeps float32 out of denormals;
``1 - T`` is 1 at float precision either way)."""
