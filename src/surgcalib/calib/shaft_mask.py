"""The shaft's direction in the image taken from the arm's mask, before the refinement starts.

Where a still clip's keypoints barely constrain the shaft (a jaw turned away leaves the pivot and a dot or
two near the shaft's end), the initialisation can put the shaft tens of degrees off in the image. The
silhouette loss cannot turn it back from there: its gradient lives at the rendered edges, and the RCM
point formed from those shaft lines holds them. The mask shows the shaft's whole visible length: the
centre line of its band, away from the wrist and jaws, is the shaft's image direction whatever the
instrument's dimensions.

:func:`align_to_masks` turns every initial pose about the viewing ray through its jaw pivot (the point the
keypoints fix best) until the projected shaft runs along the mask's shaft. A frame whose mask shows no band
of shaft (:func:`mask_shaft_direction`) keeps its pose.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from surgcalib.calib.pnp import PnPInit
from surgcalib.geometry.camera import project_rigid_np

WRIST_RADIUS_M = 0.015
"""Mask pixels within this distance of the jaw pivot (at its depth) are wrist and jaws, not shaft: the
LND's pitch axis is 9.1 mm proximal of the pivot and its jaws 10.2 mm long, with room for +-20 % in both."""
SHAFT_RADIUS_M = 0.004
"""The dVRK's 8 mm instrument shafts: the band the mask's shaft should be as wide as, give or take
:data:`WIDTH_RANGE`."""
WIDTH_RANGE = (0.5, 2.0)
"""The band's width must be within these factors of the shaft's width at the pivot's depth (a shaft that
recedes or approaches, and other instruments' dimensions, fit inside; a blob of wrist or a stub cut by the
image border does not)."""
MIN_LENGTH = 1.0
"""The band's whole slices must span at least this many band widths along it."""
FULL_SLICE = 0.15
"""A slice across the band is whole where its width is within this fraction of the band's (the widest tenth)."""
SHAFT_PROBE_M = 0.05
"""The model's shaft direction in the image is that of its axis from the shaft origin to this far proximal."""
ROUNDS = 3
"""Slicing and turning are each repeated: slices across a direction that is off are cut obliquely, and a
turn about an off-centre ray turns the image line by a slightly different angle."""


@dataclass
class MaskAlignment:
    """What :func:`align_to_masks` did, per frame of the initialisation.

    Attributes:
        turned_deg: ``[N]`` the turn about the pivot's ray (deg; NaN where the mask shows no band of shaft
            or the frame has no pose).
    """

    turned_deg: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready summary for ``calibration.json``: frames turned, the median and largest turn, in words."""
        t = np.abs(self.turned_deg[np.isfinite(self.turned_deg)])
        if not len(t):
            return {"frames": 0, "median_turn_deg": None, "max_turn_deg": None,
                    "reason": "no frame's mask shows a band of shaft; the initial poses are kept"}
        return {"frames": len(t), "median_turn_deg": float(np.median(t)), "max_turn_deg": float(t.max()),
                "reason": f"{len(t)} initial poses turned onto the mask's shaft (median {np.median(t):.1f} deg, "
                          f"largest {t.max():.1f} deg)"}


def mask_shaft_direction(mask: np.ndarray, pivot_px: np.ndarray, start: np.ndarray, wrist_px: float,
                         width_px: float) -> np.ndarray | None:
    """The unit image direction ``[2]`` of the shaft in ``mask`` (bool ``[H, W]``, this arm's pixels),
    pointing from the pivot towards the shaft, or None where the mask shows no band of shaft there.

    The pixels farther than ``wrist_px`` from ``pivot_px`` on the shaft's side of it are sliced across
    ``start`` (the posed shaft's image direction, unit), one pixel per slice; a line through the slices'
    midpoints is the shaft's centre line whatever the slicing direction, and the slicing is repeated across
    it. Only whole slices count: those as wide as the band (within :data:`FULL_SLICE` of the widest tenth),
    since where the image border or another arm cuts the band, the cut slices are narrower and their
    midpoints off the centre line. The band must be a shaft's: as wide as ``width_px`` within
    :data:`WIDTH_RANGE`, its whole slices spanning at least :data:`MIN_LENGTH` widths.
    """
    v, u = np.nonzero(mask)
    rel = np.stack([u, v], axis=1).astype(np.float64) - pivot_px
    rel = rel[np.linalg.norm(rel, axis=1) > wrist_px]
    d = np.asarray(start, np.float64) / np.linalg.norm(start)
    for _ in range(ROUNDS):
        n = np.array([-d[1], d[0]])
        along, across = rel @ d, rel @ n
        side = along > 0
        if side.sum() < 50:
            return None
        slices = np.floor(along[side]).astype(int)
        lo, hi = np.full(slices.max() + 1, np.inf), np.full(slices.max() + 1, -np.inf)
        np.minimum.at(lo, slices, across[side])
        np.maximum.at(hi, slices, across[side])
        width = hi - lo + 1.0
        seen = np.isfinite(width)
        band = float(np.percentile(width[seen], 90))
        full = np.flatnonzero(seen & (np.abs(width - band) <= FULL_SLICE * band))
        if not (WIDTH_RANGE[0] * width_px <= band <= WIDTH_RANGE[1] * width_px) or len(full) < 2 \
                or full[-1] - full[0] < MIN_LENGTH * band:
            return None
        slope = np.polyfit(full + 0.5, 0.5 * (lo[full] + hi[full]), 1)[0]
        d = (d + slope * n) / np.hypot(1.0, slope)
    return d


def _image_angle(d: np.ndarray) -> float:
    return float(np.arctan2(d[1], d[0]))


def _model_direction(T_cam_shaft: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The unit image direction of the posed shaft axis, from its origin towards the proximal end."""
    ends = np.stack([np.zeros(3), [0.0, 0.0, -SHAFT_PROBE_M]])
    px = project_rigid_np(T_cam_shaft, ends, K)
    d = px[1] - px[0]
    return d / np.linalg.norm(d)


def _turn_about_ray(T: np.ndarray, p: np.ndarray, angle: float) -> np.ndarray:
    """``T`` turned by ``angle`` (rad) about the camera ray through the point ``p`` (camera frame)."""
    R = Rotation.from_rotvec(p / np.linalg.norm(p) * angle).as_matrix()
    turn = np.eye(4)
    turn[:3, :3], turn[:3, 3] = R, p - R @ p
    return turn @ T


def align_to_masks(init: PnPInit, pivots: np.ndarray, mask_of: Callable[[int], np.ndarray | None], K: np.ndarray
                   ) -> tuple[PnPInit, MaskAlignment]:
    """Turn each ok pose of ``init`` about its pivot's ray so that its shaft runs along the mask's shaft.

    Args:
        init: the per-frame poses.
        pivots: ``[N, 3]`` the jaw pivots of those poses in the camera (m).
        mask_of: ``i -> bool [H, W]`` this arm's mask of the i-th frame of ``init`` (at ``K``'s size), or
            None where the frame has none.
        K: ``[3, 3]`` the intrinsics of the masks.
    """
    T_all = init.T_cam_shaft.copy()
    turned = np.full(len(init.ok), np.nan)
    for i in np.flatnonzero(init.ok):
        p = pivots[i]
        pivot_px = (K @ p)[:2] / p[2]
        mask = mask_of(int(i))
        px_per_m = K[0, 0] / p[2]
        want = None if mask is None else mask_shaft_direction(
            mask, pivot_px, _model_direction(T_all[i], K), WRIST_RADIUS_M * px_per_m, 2 * SHAFT_RADIUS_M * px_per_m)
        if want is None:
            continue
        T, total = T_all[i], 0.0
        for _ in range(ROUNDS):
            have = _model_direction(T, K)
            angle = (_image_angle(want) - _image_angle(have) + np.pi) % (2 * np.pi) - np.pi
            T = _turn_about_ray(T, p, angle)
            total += angle
        T_all[i], turned[i] = T, np.degrees(total)
    return replace(init, T_cam_shaft=T_all), MaskAlignment(turned)
