"""Image formation of the twin: shading, keypoint dots, compositing and the camera's imperfections.

One light at the endoscope tip (between the two cameras) with inverse-square fall-off and a cone
profile; Lambert plus Blinn-Phong specular on every surface; a dark, glossy shaft; metallic wrist and
jaws that also reflect the tissue's colour; optionally, small painted keypoint dots at the positions of the
keypoint table (``docs/conventions.md``). After shading: depth-dependent defocus, motion blur of each instrument
along its image motion, vignetting, a tone curve, and signal-dependent sensor noise. Distortion is already
in the rays (:func:`surgcalib.data.synth.camera.ray_grid`), so no image is resampled.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from surgcalib.data.synth.camera import RayGrid, StereoRig, ray_grid
from surgcalib.data.synth.lnd import DEFAULT_GEOMETRY, LNDGeometry, instrument_solids
from surgcalib.data.synth.raycast import Convex, cast_grid, cast_rays
from surgcalib.data.synth.tissue import Tissue, TissueView, view_tissue


@dataclass(frozen=True)
class Material:
    """Shading parameters (linear RGB)."""

    albedo: tuple[float, float, float]
    specular: float
    shininess: float
    reflect: float  # share of the tissue's colour mirrored by the surface (metals)


#: Indexed by ``lnd.SHAFT, lnd.STEEL, lnd.JAW``.
MATERIALS = (
    Material((0.008, 0.008, 0.009), 0.22, 28.0, 0.02),
    Material((0.05, 0.05, 0.052), 0.9, 45.0, 0.45),
    Material((0.045, 0.045, 0.048), 0.7, 30.0, 0.40),
)

#: Dot colour (linear RGB) and radius (m) per keypoint index 0..6 (ids 1..7 / 8..14).
DOT_COLOURS = np.array([[0.05, 0.55, 0.12], [0.06, 0.16, 0.70], [0.75, 0.62, 0.04], [0.70, 0.08, 0.55],
                        [0.04, 0.55, 0.60], [0.06, 0.16, 0.70], [0.05, 0.55, 0.12]], np.float64)
DOT_RADIUS = np.array([0.6, 0.55, 0.55, 0.6, 0.6, 0.55, 0.6]) * 1e-3
#: Part index (``PARTS``) each keypoint's dot is painted on.
DOT_PART = (0, 1, 1, 2, 3, 1, 0)


@dataclass
class ArmState:
    """One instrument at one instant, in the left camera frame.

    Attributes:
        label: the arm's number (1 for PSM1, 3 for PSM3), written into masks.
        parts: ``[4, 4, 4]`` ``T_left_part`` (shaft, wrist, jaw_left, jaw_right).
        keypoints: ``[7, 3]`` keypoints ids 1..7 of this arm (left frame, m).
        shaft_length: visible shaft length behind the clevis (m).
        image_motion: ``{"left": [2], "right": [2]}`` pixel motion during the exposure (for motion blur).
        geometry: the instrument's dimensions.
    """

    label: int
    parts: np.ndarray
    keypoints: np.ndarray
    shaft_length: float
    image_motion: dict | None = None
    geometry: LNDGeometry = field(default=DEFAULT_GEOMETRY)

    def solids(self) -> list[tuple[Convex, np.ndarray, int]]:
        return instrument_solids(self.parts, self.shaft_length, self.geometry)


@dataclass
class View:
    """A rendered view before the camera's imperfections.

    Attributes:
        radiance: ``[H, W, 3]`` float32 linear RGB.
        mask: ``[H, W]`` uint8 arm number per pixel (0 background).
        depth: ``[H, W]`` view-frame depth of the nearest surface (m).
    """

    radiance: np.ndarray
    mask: np.ndarray
    depth: np.ndarray


class Scene:
    """A fixed endoscope, light and tissue; renders instruments in front of it for either camera.

    Args:
        rig: the stereo camera.
        tissue: the background surface.
        exposure: scales the light so that the tissue sits at mid-grey.
        paint_dots: colour the keypoint dots into the images. Without them the keypoints are still
            labelled, but nothing marks them in the images: SurgPose's markers are UV-reactive paint that
            white light does not show.
        materials: shading of ``lnd.SHAFT, lnd.STEEL, lnd.JAW`` (default :data:`MATERIALS`).
        falloff: exponent of the light's fall-off with distance (2: inverse square).
    """

    def __init__(self, rig: StereoRig, tissue: Tissue, exposure: float = 1.0, paint_dots: bool = False,
                 materials: tuple[Material, ...] = MATERIALS, falloff: float = 2.0) -> None:
        self.rig = rig
        self.tissue = tissue
        self.paint_dots = paint_dots
        self.materials = materials
        self.falloff = falloff
        # light between the two cameras, a little above them (left frame)
        self.light = 0.5 * (-rig.R.T @ rig.T) + np.array([0.0, -0.003, 0.0])
        self.grids: dict[str, RayGrid] = {s: ray_grid(rig, s) for s in ("left", "right")}
        self.tissue_views: dict[str, TissueView] = {s: view_tissue(tissue, g) for s, g in self.grids.items()}
        zc = float(np.median(self.tissue_views["left"].depth))
        self.power = exposure * 0.55 * zc**falloff / 0.6
        self.background: dict[str, np.ndarray] = {}
        for s, tv in self.tissue_views.items():
            self.background[s] = self._shade_tissue(tv, self.grids[s])
        self.tissue_mean = np.median(self.background["left"].reshape(-1, 3), axis=0)

    # ------------------------------------------------------------------------------------------ shading
    def _light_terms(self, p: np.ndarray, n: np.ndarray, origin: np.ndarray):
        """``(irradiance [M], n·l [M], n·h [M], n·v [M])`` at points ``p`` with normals ``n``."""
        to_l = self.light - p
        d2 = np.einsum("...i,...i->...", to_l, to_l)
        l = to_l / np.sqrt(d2)[..., None]
        v = origin - p
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        h = l + v
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        cone = np.clip(-l[..., 2], 0.0, 1.0) ** 3  # light guide's beam profile about the optical axis
        nl = np.einsum("...i,...i->...", n, l)
        nh = np.einsum("...i,...i->...", n, h)
        nv = np.einsum("...i,...i->...", n, v)
        fall = d2 if self.falloff == 2.0 else d2 ** (0.5 * self.falloff)
        return self.power * cone / fall, nl, nh, nv

    def _shade_tissue(self, tv: TissueView, grid: RayGrid) -> np.ndarray:
        E, nl, nh, _ = self._light_terms(tv.point, tv.normal, grid.origin)
        diffuse = tv.albedo * (E * np.clip(nl, 0.0, 1.0))[..., None]
        spec = (E * 0.35 * tv.wet * np.clip(nh, 0.0, 1.0) ** 150)[..., None]
        ambient = 0.03 * tv.albedo
        return (diffuse + spec + ambient).astype(np.float32)

    def render(self, arms: list[ArmState], side: str) -> View:
        """Ray-cast the instruments for one camera and composite them over the tissue."""
        grid = self.grids[side]
        solids, owner = [], []
        for a, arm in enumerate(arms):
            for solid, T, part in arm.solids():
                solids.append((solid, T))
                owner.append((a, part, solid.material))
        buf = cast_grid([(s, T) for s, T in solids], grid)
        tv = self.tissue_views[side]
        inst = (buf.solid >= 0) & (buf.depth < tv.depth)
        mask = np.zeros(buf.depth.shape, np.uint8)
        out = self.background[side].copy()
        depth = np.where(inst, buf.depth, tv.depth)
        idx = np.flatnonzero(inst)
        if len(idx):
            sid = buf.solid.reshape(-1)[idx]
            own = np.array(owner)[sid]  # [M, 3] arm, part, material
            t = buf.depth.reshape(-1)[idx]
            d = grid.dirs.reshape(-1, 3)[idx]
            p = grid.origin + t[:, None] * d
            n = buf.normal.reshape(-1, 3)[idx]
            v = grid.origin - p
            n = np.where((np.einsum("ij,ij->i", n, v) < 0)[:, None], -n, n)
            alb = np.array([m.albedo for m in self.materials])[own[:, 2]]
            ks = np.array([m.specular for m in self.materials])[own[:, 2]]
            sh = np.array([m.shininess for m in self.materials])[own[:, 2]]
            refl = np.array([m.reflect for m in self.materials])[own[:, 2]]
            if self.paint_dots:
                self._paint_dots(arms, side, idx, own, p, alb, ks)
            E, nl, nh, nv = self._light_terms(p, n, grid.origin)
            fres = refl * (0.6 + 0.4 * (1.0 - np.clip(nv, 0.0, 1.0)) ** 2)
            # mirror direction of the view ray: metal shows the lit tissue ahead, darkness behind
            vv = v / np.linalg.norm(v, axis=1, keepdims=True)
            r_fwd = (2.0 * nv[:, None] * n - vv) @ grid.R_view_left[2]
            env = 0.15 + 0.85 * np.clip(r_fwd, 0.0, 1.0) ** 0.7
            col = (alb * (E * np.clip(nl, 0.0, 1.0))[:, None]
                   + (E * ks * np.clip(nh, 0.0, 1.0) ** sh)[:, None]
                   + (fres * env)[:, None] * self.tissue_mean[None]
                   + 0.03 * alb)
            out.reshape(-1, 3)[idx] = col.astype(np.float32)
            labels = np.array([arm.label for arm in arms], np.uint8)
            mask.reshape(-1)[idx] = labels[own[:, 0]]
        return View(radiance=out, mask=mask, depth=depth)

    def _paint_dots(self, arms: list[ArmState], side: str, idx: np.ndarray, own: np.ndarray, p: np.ndarray,
                    alb: np.ndarray, ks: np.ndarray) -> None:
        """Colour the hit points within a dot's radius of a keypoint, on the dot's own part.

        Only the pixels of a small window around each dot's projection are tested.
        """
        H, W = self.grids[side].xn.shape
        pos = np.full(H * W, -1, np.int64)
        pos[idx] = np.arange(len(idx))
        pos = pos.reshape(H, W)
        f = max(self.rig.K_left[0, 0], self.rig.K_left[1, 1])
        for a, arm in enumerate(arms):
            uv = self.rig.project(arm.keypoints, side)
            z = arm.keypoints[:, 2]
            for k in range(len(arm.keypoints)):
                if z[k] <= 0 or not np.isfinite(uv[k]).all():
                    continue
                r = f * DOT_RADIUS[k] / z[k] + 3.0
                u0, u1 = int(max(uv[k, 0] - r, 0)), int(min(uv[k, 0] + r + 1, W))
                v0, v1 = int(max(uv[k, 1] - r, 0)), int(min(uv[k, 1] + r + 1, H))
                if u0 >= u1 or v0 >= v1:
                    continue
                cand = pos[v0:v1, u0:u1].ravel()
                cand = cand[cand >= 0]
                cand = cand[(own[cand, 0] == a) & (own[cand, 1] == DOT_PART[k])]
                on = cand[np.sum((p[cand] - arm.keypoints[k]) ** 2, axis=1) < DOT_RADIUS[k] ** 2]
                alb[on] = 0.35 * alb[on] + 0.65 * DOT_COLOURS[k]
                ks[on] *= 0.3

    # ------------------------------------------------------------------------------------------ visibility
    def visible(self, arms: list[ArmState], arm: int, side: str, tol: np.ndarray) -> np.ndarray:
        """Whether each keypoint ``[7]`` of ``arms[arm]`` is unoccluded from camera ``side``.

        A keypoint is hidden when a ray from the camera meets a surface more than ``tol[k]`` (m) in front
        of it. A jaw tip is not hidden by its own jaw (a labeller marks the apex of the jaw seen from any
        side), but by anything else, the other jaw included.
        """
        grid = self.grids[side]
        tagged = [(s, T, a, part) for a, st in enumerate(arms) for s, T, part in st.solids()]
        points = arms[arm].keypoints
        d = points - grid.origin
        z = d @ grid.R_view_left[2]  # view depth of each point
        dirs = d / z[:, None]
        t, _ = cast_rays([(s, T) for s, T, _, _ in tagged], grid.origin, dirs)
        for k, jaw_part in ((3, 2), (4, 3)):  # tips 4/5 (11/12) on jaw_left / jaw_right
            others = [(s, T) for s, T, a, part in tagged if not (a == arm and part == jaw_part)]
            t[k] = cast_rays(others, grid.origin, dirs[k:k + 1])[0][0]
        return (z > 0) & (t >= z - tol)


# ---------------------------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class Imperfections:
    """The camera's imperfections (pixel sizes refer to the written image).

    Attributes:
        defocus_px: blur sigma at the far end of the depth of field.
        focus_depth: depth in best focus (m).
        sharp_px: blur sigma in focus (optics + demosaicing).
        read_noise, shot_noise: sensor noise in linear units (std of read noise; shot variance per unit).
        vignette: strength of the corner darkening.
        jpeg_quality: 1..100 passes each finished frame through JPEG at that quality (a recorder's
            compression, before the video's own encoding); 0 leaves it.
    """

    defocus_px: float = 1.6
    focus_depth: float = 0.11
    sharp_px: float = 0.55
    read_noise: float = 0.006
    shot_noise: float = 0.0025
    vignette: float = 0.35
    jpeg_quality: int = 0


#: Margin of a noise bank beyond the image (px): frames take random crops of it.
NOISE_MARGIN = 64


def noise_bank(size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Standard-normal sensor noise ``[H + m, W + m, 3]`` float32 from which :func:`finish` crops frames."""
    W, H = size
    return rng.standard_normal((H + NOISE_MARGIN, W + NOISE_MARGIN, 3), dtype=np.float32)


def finish(view: View, grid: RayGrid, arms: list[ArmState], side: str, imp: Imperfections,
           rng: np.random.Generator, scale: float, bank: np.ndarray | None = None) -> np.ndarray:
    """Blur, vignette, tone-map and add noise: linear radiance -> ``uint8 [H, W, 3]`` RGB.

    Args:
        scale: image width / 640, to size blur kernels.
        bank: a :func:`noise_bank`; each call takes a random crop, flip and channel order of it (fast,
            and no two frames alike). ``None`` draws fresh noise.
    """
    img = view.radiance
    s0, s1 = imp.sharp_px * scale, imp.defocus_px * scale
    sharp = cv2.GaussianBlur(img, (0, 0), s0)
    soft = cv2.GaussianBlur(img, (0, 0), s1)
    inv = (1.0 / view.depth).astype(np.float32)
    w = np.clip(np.abs(inv - 1.0 / imp.focus_depth) * (1.0 / (1.0 / 0.06 - 1.0 / imp.focus_depth)), 0, 1)
    w = cv2.GaussianBlur(w, (0, 0), 2.0 * scale)[..., None]
    img = sharp + (soft - sharp) * w
    for arm in arms:
        mv = None if arm.image_motion is None else arm.image_motion.get(side)
        if mv is None or np.hypot(*mv) < 0.75:
            continue
        img = _motion_blur(img, view.mask == arm.label, np.asarray(mv, float))
    img *= (1.0 / (1.0 + (imp.vignette / 0.12) * grid.r2))[..., None]
    np.maximum(img, 0.0, out=img)
    sd = cv2.sqrt(imp.shot_noise * img + imp.read_noise**2)
    H, W = img.shape[:2]
    if bank is None:
        noise = rng.standard_normal(img.shape, dtype=np.float32)
    else:
        dy, dx = rng.integers(0, NOISE_MARGIN + 1, 2)
        sy, sx = rng.choice([-1, 1], 2)
        noise = bank[dy:dy + H, dx:dx + W][::sy, ::sx][..., rng.permutation(3)]
    img += noise * sd
    np.maximum(img, 0.0, out=img)
    tone = 1.0 - cv2.exp(img * -1.6)  # soft highlight roll-off
    out = cv2.convertScaleAbs(cv2.pow(tone, 1 / 2.2), alpha=255.0)
    if imp.jpeg_quality > 0:
        _, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(imp.jpeg_quality)])
        out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out


def _motion_blur(img: np.ndarray, region: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """Blur the instrument ``region`` along ``motion`` (px), blending it softly with its surroundings."""
    length = float(np.hypot(*motion))
    k = int(np.ceil(length)) | 1
    kern = np.zeros((k, k), np.float32)
    c = k // 2
    for s in np.linspace(-0.5, 0.5, 4 * k):
        x, y = c + s * motion[0], c + s * motion[1]
        kern[int(round(y)) % k, int(round(x)) % k] += 1.0
    kern /= kern.sum()
    ys, xs = np.nonzero(region)
    if len(ys) == 0:
        return img
    pad = k + 2
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, img.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, img.shape[1])
    sub = img[y0:y1, x0:x1]
    a = cv2.filter2D(region[y0:y1, x0:x1].astype(np.float32), -1, kern)
    blurred = cv2.filter2D(sub, -1, kern)
    out = img.copy()
    out[y0:y1, x0:x1] = sub * (1 - a[..., None]) + blurred * a[..., None]
    return out
