"""Keypoints that come in pairs whose labels are interchangeable: the assignment of labels to model points.

Three pairs of an arm's keypoints 1..7 cannot be told apart by a labeller's convention alone: the jaw
tips (4, 5), which swap with the jaw's roll, and the shaft dots (1, 7) and wrist dots (2, 6), whose
position around the axis is a choice of our model (docs/conventions.md): another recording may call
id 1 whichever dot of the pair faces the camera. So no stage takes a pair's ids at face value: either
both assignments are tried (:func:`pair_orders`, where no pose is known yet) or the assignment is the
one that reprojects better under a pose (:func:`resolve_pairs`).

An assignment is an ``order`` ``[..., 7]`` of label indices: model point ``k`` is matched with label
``order[k]`` (the identity: every id as labelled).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

PAIRS: tuple[tuple[int, int], ...] = ((3, 4), (0, 6), (1, 5))
"""0-based model indices of the interchangeable pairs: the jaw tips (ids 4, 5), the shaft dots (1, 7),
the wrist dots (2, 6)."""
TIP_PAIR = PAIRS[0]
"""The jaw tips' pair (the one :attr:`surgcalib.calib.pnp.PnPInit.swapped` reports)."""


class PairAssignment(NamedTuple):
    """Result of :func:`resolve_pairs`.

    Attributes:
        order: ``[N, 7]`` int, model point k is matched with label ``order[n, k]``.
        err: ``[N, 7]`` reprojection error (px) of model point k against its label (inf: no label).
    """

    order: np.ndarray
    err: np.ndarray


def apply_order(values: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``values [N, 7, ...]`` (labels, flags) in model order: ``out[n, k] = values[n, order[n, k]]``."""
    idx = order.reshape(order.shape + (1,) * (values.ndim - order.ndim))
    return np.take_along_axis(values, idx, axis=1)


def swapped(order: np.ndarray, pair: tuple[int, int] = TIP_PAIR) -> np.ndarray:
    """``[N]`` bool: the two labels of ``pair`` are used exchanged."""
    return order[:, pair[0]] != pair[0]


def pair_orders(have: np.ndarray, pairs: tuple[tuple[int, int], ...] = PAIRS) -> np.ndarray:
    """Every assignment of one frame's labels worth trying, ``[C, 7]`` (the identity first).

    Each pair with at least one label is tried both ways (a single label as either model point); a pair
    with none is left as it is.

    Args:
        have: ``[7]`` bool, label k is available.
    """
    free = [p for p in pairs if have[p[0]] or have[p[1]]]
    out = []
    for flips in itertools.product((False, True), repeat=len(free)):
        order = np.arange(7)
        for (a, b), flip in zip(free, flips):
            if flip:
                order[a], order[b] = b, a
        out.append(order)
    return np.stack(out)


def resolve_pairs(proj: np.ndarray, kp2d: np.ndarray, have: np.ndarray,
                  pairs: tuple[tuple[int, int], ...] = PAIRS) -> PairAssignment:
    """Per frame and pair, the assignment of its labels that reprojects better under a pose.

    A pair's labels are exchanged when the summed error of its labelled members is lower that way; a
    single label thus goes to whichever of the pair's two model points projects nearer.

    Args:
        proj: ``[N, 7, 2]`` model points projected under the pose (px).
        kp2d: ``[N, 7, 2]`` labels in label order (px, NaN = missing).
        have: ``[N, 7]`` bool, label k is available (and allowed).
    """
    e = np.where(have, np.linalg.norm(proj - kp2d, axis=-1), np.inf)
    order = np.tile(np.arange(7), (len(kp2d), 1))
    for a, b in pairs:
        e_ab = np.where(have[:, b], np.linalg.norm(proj[:, a] - kp2d[:, b], axis=-1), np.inf)
        e_ba = np.where(have[:, a], np.linalg.norm(proj[:, b] - kp2d[:, a], axis=-1), np.inf)
        fin = lambda x: np.where(np.isfinite(x), x, 0.0)  # noqa: E731
        flip = fin(e_ab) + fin(e_ba) < fin(e[:, a]) + fin(e[:, b])
        order[flip, a], order[flip, b] = b, a
        e[flip, a], e[flip, b] = e_ab[flip], e_ba[flip]
    return PairAssignment(order, e)
