"""Training-time augmentation for endoscope frames (numpy/OpenCV, one sample at a time).

What a real endoscope changes between the twin and the clinic, and what is simulated here:
scale/rotation/translation of the view (:func:`random_affine`), white balance, exposure and tissue colour
(:func:`colour_jitter`), highlights on the metal (:func:`add_specular`), defocus (:func:`blur`) and sensor
noise (:func:`add_noise`). There is no horizontal flip: a mirrored frame shows a mirror-image
instrument (the keypoints' handedness changes) with the arms on the "wrong" sides (PSM1 is the
right-hand instrument in SurgPose), which no real frame shows; swapping ids on a flip would teach the
network a chirality that never occurs.

Keypoints are ``[..., 2]`` pixel coordinates (pixel centres at integers, ``docs/conventions.md``), NaN
when missing; they leave the frame -> NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class AugmentConfig:
    """Strengths of each augmentation (0 turns one off)."""

    scale: float = 1.3
    """Zoom factor range: log-uniform in [1/scale, scale]."""
    rotate_deg: float = 12.0
    """Rotation about the image centre, uniform in [-rotate_deg, rotate_deg]."""
    translate: float = 0.12
    """Shift, uniform in [-translate, translate] times the image width/height."""
    brightness: float = 0.3
    """Gain, uniform in [1 - brightness, 1 + brightness]."""
    contrast: float = 0.3
    """Contrast about the mean, uniform in [1 - contrast, 1 + contrast]."""
    saturation: float = 0.3
    """Blend with grey, uniform in [1 - saturation, 1 + saturation]."""
    hue_deg: float = 10.0
    """Hue rotation, uniform in [-hue_deg, hue_deg] degrees."""
    white_balance: float = 0.1
    """Independent per-channel gain, uniform in [1 - white_balance, 1 + white_balance]."""
    specular_prob: float = 0.5
    """Probability of adding specular highlight blobs to a frame."""
    specular_max_blobs: int = 4
    """At most this many highlight blobs (1..max)."""
    blur_prob: float = 0.3
    """Probability of a Gaussian (defocus) blur."""
    blur_sigma: float = 1.5
    """Blur sigma, uniform in [0.3, blur_sigma] px."""
    noise_std: float = 5.0
    """Sensor noise std, uniform in [0, noise_std] grey levels (0-255)."""


def random_affine(rng: np.random.Generator, size: tuple[int, int], cfg: AugmentConfig) -> np.ndarray:
    """A random 2x3 affine (zoom, rotation, shift about the image centre), pixel-centre coordinates.

    Args:
        size: image (W, H).
    """
    w, h = size
    s = float(np.exp(rng.uniform(-np.log(cfg.scale), np.log(cfg.scale)))) if cfg.scale > 1 else 1.0
    a = np.deg2rad(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg))
    tx, ty = rng.uniform(-cfg.translate, cfg.translate, 2) * (w, h)
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    R = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    t = c + (tx, ty) - R @ c
    return np.concatenate([R, t[:, None]], 1)


def warp_sample(image: np.ndarray, mask: np.ndarray | None, points: np.ndarray, A: np.ndarray):
    """Apply the affine ``A`` to an image, its class mask and its keypoints.

    Args:
        image: ``uint8 [H, W, 3]``.
        mask: ``uint8 [H, W]`` classes or None.
        points: ``[..., 2]`` pixels, NaN = missing.

    Returns:
        (image, mask, points) warped; points outside the image become NaN. Borders are black (the
        endoscope's vignette), never reflected (a reflection would copy instruments without labels).
    """
    h, w = image.shape[:2]
    img = cv2.warpAffine(image, A, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    m = None
    if mask is not None:
        m = cv2.warpAffine(mask, A, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    p = points @ A[:, :2].T + A[:, 2]
    out = (p[..., 0] < -0.5) | (p[..., 0] > w - 0.5) | (p[..., 1] < -0.5) | (p[..., 1] > h - 0.5)
    p[out] = np.nan
    return img, m, p.astype(np.float32)


def colour_jitter(rng: np.random.Generator, image: np.ndarray, cfg: AugmentConfig) -> np.ndarray:
    """Gain, contrast, saturation, hue and white balance. ``uint8 [H,W,3]`` RGB -> float32 0-255."""
    img = image.astype(np.float32)
    if cfg.hue_deg > 0:
        hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV_FULL)  # hue 0..255 for 0..360 deg
        shift = rng.uniform(-cfg.hue_deg, cfg.hue_deg) * 256.0 / 360.0
        hsv[..., 0] = ((hsv[..., 0].astype(np.float32) + shift) % 256).astype(np.uint8)
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL).astype(np.float32)
    img *= rng.uniform(1 - cfg.white_balance, 1 + cfg.white_balance, 3).astype(np.float32)
    img *= np.float32(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness))
    mean = img.mean()
    img = (img - mean) * np.float32(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)) + mean
    grey = img.mean(axis=2, keepdims=True)
    img = (img - grey) * np.float32(rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)) + grey
    return img


def add_specular(rng: np.random.Generator, img: np.ndarray, mask: np.ndarray | None, cfg: AugmentConfig) -> np.ndarray:
    """Add 1..``specular_max_blobs`` saturated elliptical highlights, mostly on the instruments.

    Args:
        img: float32 ``[H, W, 3]`` 0-255 (modified and returned).
        mask: class mask, used to put highlights on metal where there is any.
    """
    h, w = img.shape[:2]
    n = int(rng.integers(1, cfg.specular_max_blobs + 1))
    fg = np.argwhere(mask > 0) if mask is not None else np.zeros((0, 2))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    for _ in range(n):
        if len(fg) and rng.random() < 0.7:
            cy, cx = fg[rng.integers(len(fg))]
        else:
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        sa, sb = rng.uniform(1.0, max(0.02 * w, 1.5), 2)  # small windows: blobs of at least 1-1.5 px
        ang = rng.uniform(0, np.pi)
        dx, dy = xx - cx, yy - cy
        u = dx * np.cos(ang) + dy * np.sin(ang)
        v = -dx * np.sin(ang) + dy * np.cos(ang)
        a = np.exp(-0.5 * ((u / sa) ** 2 + (v / sb) ** 2))[..., None] * rng.uniform(0.6, 1.0)
        img = img * (1 - a) + 255.0 * a
    return img


def blur(rng: np.random.Generator, img: np.ndarray, cfg: AugmentConfig) -> np.ndarray:
    """Gaussian blur with a random sigma in [0.3, ``blur_sigma``]."""
    s = rng.uniform(0.3, cfg.blur_sigma)
    return cv2.GaussianBlur(img, (0, 0), s)


def add_noise(rng: np.random.Generator, img: np.ndarray, cfg: AugmentConfig) -> np.ndarray:
    """Additive Gaussian noise with a random std in [0, ``noise_std``]."""
    std = rng.uniform(0, cfg.noise_std)
    return img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(std)


def augment(rng: np.random.Generator, image: np.ndarray, mask: np.ndarray | None, points: np.ndarray,
            cfg: AugmentConfig):
    """The full training augmentation of one sample.

    Args:
        image: ``uint8 [H, W, 3]`` RGB.
        mask: ``uint8 [H, W]`` classes (0/1/2) or None.
        points: ``[..., 2]`` pixel coordinates, NaN = missing.

    Returns:
        (image ``uint8 [H, W, 3]``, mask or None, points) after augmentation.
    """
    h, w = image.shape[:2]
    image, mask, points = warp_sample(image, mask, points.astype(np.float64), random_affine(rng, (w, h), cfg))
    return photometric(rng, image, mask, cfg), mask, points


def photometric(rng: np.random.Generator, image: np.ndarray, mask: np.ndarray | None, cfg: AugmentConfig) -> np.ndarray:
    """Colour, highlights (on ``mask``'s instruments where given), blur and noise: ``uint8`` in and out."""
    img = colour_jitter(rng, image, cfg)
    if cfg.specular_prob > 0 and rng.random() < cfg.specular_prob:
        img = add_specular(rng, img, mask, cfg)
    if cfg.blur_prob > 0 and rng.random() < cfg.blur_prob:
        img = blur(rng, img, cfg)
    if cfg.noise_std > 0:
        img = add_noise(rng, img, cfg)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)
