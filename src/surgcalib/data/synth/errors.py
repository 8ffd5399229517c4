"""The twin's kinematic error model: what the dVRK reports versus where the instrument really is.

``reported = true + error`` per joint q1..q6 and the jaw, with (magnitudes from
``../shared/docs/dvrk-kinematics.md`` and the literature it cites):

- constant offsets: q1, q2 1-3°, insertion q3 2-6 mm (``realistic``), small ones on q4-q6 and the jaw;
- direction-dependent backlash on q4-q6 and the jaw: a play operator of width ``b`` (a few degrees), so
  the error flips sign when the joint reverses;
- pose-dependent cable stretch / compliance: a gain on the joint's own value (q3-q6, jaw), the wrist yaw
  and jaw pulled by the grip, a gravity-like pitch sag that grows with insertion, and a smooth
  pose-dependent error field on q1, q2 (arm compliance, 0.3-0.7°: about 1 mm at the tip, not rigid);
- white measurement noise.

``none`` is the identity (for tests); ``low`` halves the magnitudes, ``severe`` doubles them. The images always show the true
pose; ``api_jp_data``/``api_cp_data``/``gripper_angle`` carry the reported one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: Noise levels accepted by ``surgcalib synth --noise``.
LEVELS = ("none", "low", "realistic", "severe")
#: Magnitude factor of each level (the module docstring's magnitudes are ``realistic``).
GAIN = {"low": 0.5, "realistic": 1.0, "severe": 2.0}
#: Names of the seven error channels.
CHANNELS = ("q1", "q2", "q3", "q4", "q5", "q6", "jaw")

_DEG = np.pi / 180.0


@dataclass(frozen=True)
class ErrorModel:
    """Error parameters of one arm (radians, metres; ``[7]`` arrays over :data:`CHANNELS`).

    Attributes:
        level: one of :data:`LEVELS`.
        offset: constant offset.
        backlash: full width of the backlash dead band.
        stretch: gain of the error on the joint's own value (``e = k q``).
        grip_coupling: ``(q6, jaw)`` error per radian of jaw opening (cable tension of the grip).
        sag: q2 error per metre of insertion beyond 0.12 m (gravity on a longer lever).
        field: ``[2, 5]`` per q1, q2: amplitude (rad), three spatial frequencies (per rad, rad, 0.1 m) and a
            phase of ``a sin(w1 q1 + w2 q2 + w3 q3 / 0.1 + phi)``.
        noise: standard deviation of white noise.
    """

    level: str
    offset: np.ndarray
    backlash: np.ndarray
    stretch: np.ndarray
    grip_coupling: np.ndarray
    sag: float
    field: np.ndarray
    noise: np.ndarray

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()} | {
            "channels": list(CHANNELS), "units": "rad (q1, q2, q4-q6, jaw), m (q3)",
            "model": "reported = true + offset + backlash play + stretch*true + grip coupling + sag + pose field + noise",
        }

    def apply(self, q: np.ndarray, jaw: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Reported joints ``[N, 6]`` and jaw ``[N]`` from the true ones (time order matters: backlash)."""
        x = np.concatenate([q, jaw[:, None]], axis=1)
        e = np.broadcast_to(self.offset, x.shape).copy()
        e += self.stretch * x
        e[:, 5] += self.grip_coupling[0] * np.clip(jaw, 0.0, None)
        e[:, 6] += self.grip_coupling[1] * np.abs(q[:, 5])
        e[:, 1] += self.sag * (q[:, 2] - 0.12)
        for i in range(2):
            a, w1, w2, w3, phi = self.field[i]
            e[:, i] += a * np.sin(w1 * q[:, 0] + w2 * q[:, 1] + w3 * q[:, 2] / 0.1 + phi)
        e += _play(x, self.backlash, rng)
        e += rng.standard_normal(x.shape) * self.noise
        r = x + e
        return r[:, :6], r[:, 6]


def _play(x: np.ndarray, width: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Backlash error ``[N, 7]``: the encoder side leads the joint by up to ``width/2``, by direction."""
    half = width / 2.0
    y = x[0] + rng.uniform(-1.0, 1.0, x.shape[1]) * half
    out = np.empty_like(x)
    for n in range(len(x)):
        y = np.clip(y, x[n] - half, x[n] + half)
        out[n] = x[n] - y
    return out


def _signed(rng: np.random.Generator, lo: float, hi: float, n: int = 1) -> np.ndarray:
    return rng.choice([-1.0, 1.0], n) * rng.uniform(lo, hi, n)


def sample_error_model(level: str, rng: np.random.Generator) -> ErrorModel:
    """Draw one arm's error parameters for ``level`` (see the module docstring for the magnitudes)."""
    if level not in LEVELS:
        raise ValueError(f"noise level must be one of {LEVELS}, got {level!r}")
    z = np.zeros(7)
    if level == "none":
        return ErrorModel(level, z, z.copy(), z.copy(), np.zeros(2), 0.0, np.zeros((2, 5)), z.copy())
    g = GAIN[level]
    offset = np.concatenate([
        _signed(rng, 1.0 * g, 3.0 * g, 2) * _DEG,
        _signed(rng, 0.002 * g, 0.006 * g),
        _signed(rng, 0.0, 1.5 * g, 3) * _DEG,
        _signed(rng, 0.0, 3.0 * g) * _DEG,
    ])
    backlash = np.array([0.0, 0.0, 0.0, *rng.uniform(1.0, 3.0, 1), *rng.uniform(2.0, 5.0, 2),
                         *rng.uniform(2.0, 5.0, 1)]) * _DEG * g
    stretch = np.array([0.0, 0.0, *_signed(rng, 0.005, 0.02), *_signed(rng, 0.0, 0.01),
                        *_signed(rng, 0.03, 0.08, 2), *_signed(rng, 0.03, 0.08)]) * g
    grip = np.array([*_signed(rng, 0.02, 0.05), *_signed(rng, 0.02, 0.05)]) * g
    sag = float(_signed(rng, 0.05, 0.15)[0]) * g
    field = np.stack([np.array([rng.uniform(0.3, 0.7) * _DEG * g, *rng.uniform(2.5, 6.0, 3), rng.uniform(0, 2 * np.pi)])
                      for _ in range(2)])
    noise = np.array([0.005 * _DEG, 0.005 * _DEG, 1e-5, 0.05 * _DEG, 0.05 * _DEG, 0.05 * _DEG, 0.1 * _DEG]) * g
    return ErrorModel(level, offset, backlash, stretch, grip, sag, field, noise)
