"""The tissue background of the twin: a textured, bumpy height field behind the instruments.

The surface is ``z = h(x, y)`` in the left camera frame (metres), a tilted plane at ~190-260 mm with
smooth bumps and folds; its albedo is procedural noise in reddish/pink tissue colours with darker vessels
and pale fatty patches, plus a wetness map for specular highlights. Both cameras see the same surface, so
stereo matches are geometrically consistent. Everything is drawn from one ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from surgcalib.data.synth.camera import RayGrid

_HALF = 0.17         # half-extent of the texture square (m)


@dataclass(frozen=True)
class Tissue:
    """A height field with texture maps on the square ``[-_HALF, _HALF]^2`` of the left camera's (x, y).

    Attributes:
        n: texels per side.
        height: ``[N, N]`` float32 depth z (m) of the surface at each texel.
        albedo: ``[N, N, 3]`` float32 linear RGB albedo.
        wet: ``[N, N]`` float32 specular strength.
        depth_range: ``(min, max)`` of ``height`` over the texture (m).
    """

    n: int
    height: np.ndarray
    albedo: np.ndarray
    wet: np.ndarray
    depth_range: tuple[float, float]

    def texel(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Texel coordinates (float32 maps for ``cv2.remap``) of metric ``(x, y)``."""
        s = (self.n - 1) / (2 * _HALF)
        return ((x + _HALF) * s).astype(np.float32), ((y + _HALF) * s).astype(np.float32)

    def sample(self, img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear lookup of a texture map at metric ``(x, y)`` (any shape; channels last)."""
        x, y = np.asarray(x), np.asarray(y)
        n = x.size
        cols = 1024
        pad = (-n) % cols  # cv2.remap wants both map sides below 32767
        mx, my = self.texel(np.pad(x.reshape(-1), (0, pad)).reshape(-1, cols),
                            np.pad(y.reshape(-1), (0, pad)).reshape(-1, cols))
        out = cv2.remap(img, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return out.reshape((-1,) + img.shape[2:])[:n].reshape(x.shape + img.shape[2:])

    def depth_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Surface depth z (m) at metric lateral positions (same shape as ``x``)."""
        return self.sample(self.height, x, y).astype(np.float64)


def _noise(rng: np.random.Generator, n: int, cells: int) -> np.ndarray:
    """Smooth value noise in [-1, 1] of ``cells`` cells per side, upsampled bicubically to ``n``."""
    g = rng.uniform(-1.0, 1.0, (cells + 3, cells + 3)).astype(np.float32)
    big = cv2.resize(g, (n + 3 * n // cells, n + 3 * n // cells), interpolation=cv2.INTER_CUBIC)
    o = n // cells
    return big[o:o + n, o:o + n]


def _fbm(rng: np.random.Generator, n: int, base: int, octaves: int, gain: float = 0.5) -> np.ndarray:
    out = np.zeros((n, n), np.float32)
    amp, tot = 1.0, 0.0
    for k in range(octaves):
        out += amp * _noise(rng, n, base * 2**k)
        tot += amp
        amp *= gain
    return out / tot


def make_tissue(rng: np.random.Generator, near: float = 0.19, far: float = 0.26, n: int = 1024) -> Tissue:
    """Draw a tissue surface: a tilted plane at depth ``near..far`` (m at the image centre) plus relief.

    ``n`` texels per side over 0.34 m; the random draws do not depend on ``n`` (same seed, same tissue).
    """
    ax = np.linspace(-_HALF, _HALF, n, dtype=np.float32)
    X, Y = np.meshgrid(ax, ax)
    z0 = rng.uniform(near, far)
    tilt = rng.uniform(-0.35, 0.35, 2)
    relief = 0.012 * _fbm(rng, n, 3, 3) + 0.0025 * _fbm(rng, n, 12, 3) + 0.0006 * _fbm(rng, n, 60, 2)
    height = (z0 + tilt[0] * X + tilt[1] * Y + relief).astype(np.float32)
    height = np.maximum(height, 0.12)
    # albedo: muscle red <-> pink, pale fatty patches, darker crevices, vessels
    t = 0.5 + 0.5 * _fbm(rng, n, 6, 5, 0.55)
    red = np.array([0.42, 0.05, 0.04], np.float32)
    pink = np.array([0.72, 0.22, 0.20], np.float32)
    fat = np.array([0.78, 0.58, 0.36], np.float32)
    alb = red[None, None] * (1 - t[..., None]) + pink[None, None] * t[..., None]
    f = np.clip((_fbm(rng, n, 4, 4) - 0.35) * 3.0, 0.0, 1.0)
    alb = alb * (1 - 0.7 * f[..., None]) + fat[None, None] * 0.7 * f[..., None]
    fine = 1.0 + 0.25 * _fbm(rng, n, 48, 3) + 0.15 * np.abs(_fbm(rng, n, 160, 2))
    alb = alb * fine[..., None]
    vessels = np.zeros((n, n), np.float32)
    k = n / 1024.0  # vessels are drawn in texels: keep their metric size
    for _ in range(int(rng.integers(10, 22))):
        p = rng.uniform(0, 1, 2) * n
        ang = rng.uniform(0, 2 * np.pi)
        pts = []
        for _ in range(int(rng.integers(15, 50))):
            pts.append(p.copy())
            ang += rng.normal(0, 0.25)
            p = p + 8.0 * k * np.array([np.cos(ang), np.sin(ang)])
        cv2.polylines(vessels, [np.array(pts, np.int32)], False, float(rng.uniform(0.5, 1.0)),
                      thickness=max(1, int(round(int(rng.integers(1, 4)) * k))), lineType=cv2.LINE_AA)
    vessels = cv2.GaussianBlur(vessels, (0, 0), 1.2 * k)
    vcol = np.array([0.30, 0.03, 0.06], np.float32)
    alb = alb * (1 - 0.6 * vessels[..., None]) + vcol * 0.6 * vessels[..., None]
    crevice = np.clip(-relief / 0.01, 0.0, 1.0)
    alb = alb * (1 - 0.35 * crevice[..., None])
    wet = np.clip(3.0 * _fbm(rng, n, 24, 3) - 0.5, 0.0, 1.0) * (1 - 0.5 * f)
    return Tissue(n=n, height=height, albedo=np.ascontiguousarray(alb, dtype=np.float32), wet=wet.astype(np.float32),
                  depth_range=(float(height.min()), float(height.max())))


@dataclass(frozen=True)
class TissueView:
    """The tissue seen by one camera: per pixel depth (view z), position and normal (left frame), maps."""

    depth: np.ndarray     # [H, W] view-frame z (the ray parameter of RayGrid)
    point: np.ndarray     # [H, W, 3] left frame
    normal: np.ndarray    # [H, W, 3] left frame, unit, facing the camera
    albedo: np.ndarray    # [H, W, 3]
    wet: np.ndarray       # [H, W]


def view_tissue(tissue: Tissue, grid: RayGrid, iters: int = 12) -> TissueView:
    """Intersect every pixel ray of ``grid`` with the height field (fixed-point iteration on depth)."""
    o, d = grid.origin, grid.dirs
    t = np.full(grid.xn.shape, 0.5 * sum(tissue.depth_range))
    for _ in range(iters):
        p = o + t[..., None] * d
        z = tissue.depth_at(p[..., 0], p[..., 1])
        t = (z - o[2]) / d[..., 2]
    p = o + t[..., None] * d
    s = (2 * _HALF) / (tissue.n - 1)
    gy, gx = np.gradient(cv2.GaussianBlur(tissue.height, (0, 0), 3.0 * tissue.n / 1024).astype(np.float64), s)
    hx = tissue.sample(gx.astype(np.float32), p[..., 0], p[..., 1]).astype(np.float64)
    hy = tissue.sample(gy.astype(np.float32), p[..., 0], p[..., 1]).astype(np.float64)
    n = np.stack([hx, hy, -np.ones_like(hx)], -1)  # outward (towards the camera) of z - h(x, y) = 0
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return TissueView(depth=t, point=p, normal=n, albedo=tissue.sample(tissue.albedo, p[..., 0], p[..., 1]),
                      wet=tissue.sample(tissue.wet, p[..., 0], p[..., 1]))
