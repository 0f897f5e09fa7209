"""Camera model and frame rendering for simulated fingertips.

The pin tips from :func:`tactile.sim.model.deform_pins` go through an OpenCV fisheye camera
(``cv2.fisheye.projectPoints``: intrinsics, k1..k4 distortion, a slightly misaligned camera), each tip
disc becoming the ellipse that the projection's local Jacobian maps it to. A raw grey frame is drawn
(dark skin, lit pins with vignetting and an uneven LED gradient, the skin's rim with LED glints, blur,
camera noise) and then processed exactly as the Bristol group's pipeline does a real one: Gaussian
adaptive threshold ``[block, C]`` and the circle mask. The result is a single-channel uint8 frame with
only 0 and 255, like the real ``processed_images/``.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

from tactile.sim.model import Fingertip, _check_poses, _stable_seed, deform_pins, pin_lattice

# Sub-pixel precision of cv2 drawing (coordinates are multiplied by 2**_SHIFT).
_SHIFT = 4
_NOISE_BANK = 6
_NOISE_MARGIN = 32


class _Camera:
    def __init__(self, tip: Fingertip):
        w, h = tip.frame_width, tip.frame_height
        cx = (w - 1) / 2.0 + tip.principal_offset_px[0]
        cy = (h - 1) / 2.0 + tip.principal_offset_px[1]
        self.K = np.array([[tip.focal_px, 0, cx], [0, tip.focal_px * tip.aspect, cy], [0, 0, 1]], np.float64)
        self.D = np.array(tip.distortion, np.float64).reshape(4, 1)
        tilt = np.radians(np.array([tip.camera_tilt_deg[0], tip.camera_tilt_deg[1], 0.0]))
        self.rvec = tilt.reshape(3, 1)
        self.tvec = np.array([0.0, 0.0, tip.camera_distance_mm]).reshape(3, 1)
        self.centre = (cx, cy)

        self.R = cv2.Rodrigues(self.rvec)[0]

    def project(self, points: np.ndarray) -> np.ndarray:
        """``(..., 3)`` sensor-frame points (mm) -> ``(..., 2)`` pixels.

        OpenCV's fisheye model written out in numpy (``cv2.fisheye.projectPoints`` also computes
        Jacobians we do not need; tests check the two agree).
        """
        pc = points @ self.R.T + self.tvec[:, 0]
        z = np.maximum(pc[..., 2], 1e-9)
        a, b = pc[..., 0] / z, pc[..., 1] / z
        r = np.sqrt(a * a + b * b)
        th = np.arctan(r)
        th2 = th * th
        k1, k2, k3, k4 = self.D[:, 0]
        thd = th * (1 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4))))
        scale = np.where(r > 1e-12, thd / np.maximum(r, 1e-12), 1.0)
        u = self.K[0, 0] * a * scale + self.K[0, 2]
        v = self.K[1, 1] * b * scale + self.K[1, 2]
        return np.stack([u, v], -1)


@lru_cache(maxsize=16)
def _assets(tip: Fingertip) -> dict:
    """Per-fingertip constants: camera, static background, illumination, noise bank, circle mask."""
    cam = _Camera(tip)
    w, h = tip.frame_width, tip.frame_height
    rng = np.random.default_rng(_stable_seed(tip) ^ 0x5EED)
    lat = pin_lattice(tip)
    tip_r = tip.skin_radius_mm - tip.pin_depth_mm
    # Image radius of the outermost ring and the ring spacing there (for the rim's placement).
    th = math.radians(tip.dome_angle_deg)
    outer = cam.project(np.array([[tip_r * math.sin(th), 0, tip_r * math.cos(th)]]))[0]
    r_outer = float(np.hypot(outer[0] - cam.centre[0], outer[1] - cam.centre[1]))
    spacing_px = r_outer / tip.pin_rings

    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    dx, dy = xx - cam.centre[0], yy - cam.centre[1]
    rho = np.sqrt(dx * dx + dy * dy) / r_outer
    ang = np.arctan2(dy, dx)
    g, g_dir = tip.light_gradient
    illum = (1.0 - tip.vignetting * np.minimum(rho, 1.3) ** 2) * (1.0 + g * np.cos(ang - math.radians(g_dir)) * rho)

    # The sensor's rim beyond the skin is lit: a bright band round the pin field (so centred on the optical
    # axis, not on the crop) whose steep inner edge lies about at the circle mask. Between the outermost
    # pins and that edge the skin curls down into a dark moat; the curved fall and the bright edge keep the
    # moat under the adaptive threshold's local mean, so it comes out black as in real frames (a wide flat
    # dark band would come out as white speckle). Where the edge's uneven radius, its blotches and the LED
    # glints reach inside the mask they come out as the ragged white rim fragments of real frames.
    r_px = rho * r_outer
    wobble = sum(rng.uniform(0.3, 1.2) * np.cos(k * ang + rng.uniform(0, 2 * np.pi)) for k in range(1, 7))
    edge = tip.circle_mask_radius + 2.0 + wobble
    moat_in = r_outer * (1.0 + 0.5 / tip.pin_rings)
    mid = 0.5 * (moat_in + np.maximum(edge, moat_in + 6.0))
    half = mid - moat_in
    valley = np.where(r_px < mid, np.minimum(1.0, 0.3 + 0.7 * ((r_px - mid) / half) ** 2), 0.3)
    interior = tip.background_level * illum * valley
    around = np.clip(
        0.8 + sum(rng.uniform(0.05, 0.2) * np.cos(k * ang + rng.uniform(0, 2 * np.pi)) for k in range(1, 4)), 0.3, None
    )
    ring = around / (1.0 + np.exp(np.clip(-(r_px - edge) / 1.5, -50, 50)))
    for g_ang, g_width, g_level in tip.rim_glints:
        d = np.degrees(np.angle(np.exp(1j * (ang - math.radians(g_ang)))))
        ring = ring + (g_level / max(tip.rim_level, 1.0)) * np.exp(
            -((d / g_width) ** 2) - (((r_px - edge + 6.0) / 5.0) ** 2)
        )
    blotch = cv2.resize(rng.uniform(0.2, 1.8, (h // 6 + 1, w // 6 + 1)).astype(np.float32), (w, h))
    rim = tip.rim_level * ring * blotch
    background = np.clip(interior + rim, 0, 255).astype(np.uint8)

    noise = np.rint(tip.noise_level * rng.standard_normal((_NOISE_BANK, h + _NOISE_MARGIN, w + _NOISE_MARGIN)))
    # Split into positive and negative parts: two saturating uint8 ops per frame instead of int16 maths.
    noise_pos = np.clip(noise, 0, 255).astype(np.uint8)
    noise_neg = np.clip(-noise, 0, 255).astype(np.uint8)
    mask = np.zeros((h, w), np.uint8)
    cv2.circle(
        mask,
        (int(round((w - 1) * 8)), int(round((h - 1) * 8))),
        int(round(tip.circle_mask_radius * 16)),
        255,
        -1,
        cv2.LINE_8,
        4,
    )
    return {
        "camera": cam,
        "background": background,
        "illum": illum.astype(np.float32),
        "noise_pos": noise_pos,
        "noise_neg": noise_neg,
        "mask": mask,
        "lattice": lat,
        "r_outer": r_outer,
        "spacing_px": spacing_px,
    }


@lru_cache(maxsize=64)
def _gaussian_kernel(sigma: float) -> np.ndarray:
    return cv2.getGaussianKernel(2 * max(1, math.ceil(3 * sigma)) + 1, sigma)


def gaussian_blur(image: np.ndarray, sigma: float, border: int = cv2.BORDER_REFLECT_101) -> np.ndarray:
    """Gaussian blur with a +-3 sigma kernel as two 1-D passes (``cv2.GaussianBlur``'s bit-exact 8-bit path
    is several times slower; results differ by at most one grey level)."""
    k = _gaussian_kernel(round(float(sigma), 4))
    return cv2.sepFilter2D(image, -1, k, k, borderType=border)


def adaptive_threshold(grey: np.ndarray, block: int, c: int) -> np.ndarray:
    """``cv2.adaptiveThreshold`` (Gaussian, binary) with its local mean computed at quarter resolution.

    The Gaussian's sigma for the real sets' block 61 is 9.5 px, smooth enough that the mean taken on a 4x
    downsampled frame and upsampled linearly differs from the exact one by under a grey level almost
    everywhere (0.3% of pixels flip); it halves the frame's cost. Blocks under 25 px use the exact call.
    """
    if block < 25:
        return cv2.adaptiveThreshold(grey, 255, cv2.ADAPTIVE_THRESH_GAUSSIAN_C, cv2.THRESH_BINARY, block, c)
    h, w = grey.shape
    sigma = 0.3 * ((block - 1) * 0.5 - 1) + 0.8  # OpenCV's sigma for a given kernel size
    small = cv2.resize(grey, (w // 4, h // 4), interpolation=cv2.INTER_AREA)
    mean = gaussian_blur(small, sigma / 4, cv2.BORDER_REPLICATE)
    mean = cv2.resize(mean, (w, h), interpolation=cv2.INTER_LINEAR)
    # White where grey > mean - C, i.e. grey + C > mean (saturating; exact except at mean = 255).
    return cv2.compare(cv2.add(grey, c) if c >= 0 else cv2.subtract(grey, -c), mean, cv2.CMP_GT)


def _tangents(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = np.where(np.abs(normal[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    t1 = np.cross(normal, ref)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    return t1, np.cross(normal, t1)


def pin_ellipses(tip: Fingertip, poses: np.ndarray) -> dict[str, np.ndarray]:
    """Image ellipses of the pin tips: centres ``(B, N, 2)``, semi-axes ``(B, N, 2)``, angle (deg) ``(B, N)``."""
    poses = _check_poses(poses)
    assets = _assets(tip)
    lat = assets["lattice"]
    tips, normal, mech = deform_pins(tip, poses)
    t1, t2 = _tangents(normal)
    rad = lat["radius"][None, :, None]
    pts = np.stack([tips, tips + rad * t1, tips + rad * t2], 2)  # (B, N, 3, 3)
    img = assets["camera"].project(pts)
    centre = img[:, :, 0]
    a1, a2 = img[:, :, 1] - centre, img[:, :, 2] - centre
    # The disc's image is the ellipse {a1 cos t + a2 sin t}: axes from the eigen-decomposition of M M^T.
    s00 = a1[..., 0] ** 2 + a2[..., 0] ** 2
    s11 = a1[..., 1] ** 2 + a2[..., 1] ** 2
    s01 = a1[..., 0] * a1[..., 1] + a2[..., 0] * a2[..., 1]
    tr, det = s00 + s11, s00 * s11 - s01**2
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0.0))
    major = np.sqrt(np.maximum(tr / 2 + disc, 0.0))
    minor = np.sqrt(np.maximum(tr / 2 - disc, 0.0))
    angle = np.degrees(0.5 * np.arctan2(2 * s01, s00 - s11))
    return {"centre": centre, "axes": np.stack([major, minor], -1), "angle": angle, "mechanics": mech}


def render_frames(
    tip: Fingertip, poses: np.ndarray, rng: np.random.Generator | int | None = None, raw: bool = False
) -> np.ndarray:
    """Frames ``(B, H, W)`` uint8 for contact poses ``(B, 6)`` (:data:`~tactile.sim.model.POSE_COLUMNS`).

    Processed (default): binary 0/255 like the real ``processed_images/``. ``raw=True`` returns the grey
    camera crop before the adaptive threshold and mask. ``rng`` draws the per-frame noise and exposure
    (a seed or Generator; the same seed gives the same frames; None draws fresh entropy).
    """
    poses = _check_poses(poses)
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    assets = _assets(tip)
    lat = assets["lattice"]
    h, w = tip.frame_height, tip.frame_width
    ell = pin_ellipses(tip, poses)
    b = len(poses)
    gains = np.clip(1.0 + tip.exposure_jitter * rng.standard_normal(b), 0.5, 1.5)
    bank = rng.integers(0, _NOISE_BANK, b)
    offsets = rng.integers(0, _NOISE_MARGIN + 1, (b, 2))

    # Pin brightness follows the illumination where the pin is imaged.
    cx = np.clip(np.rint(ell["centre"][..., 0]).astype(int), 0, w - 1)
    cy = np.clip(np.rint(ell["centre"][..., 1]).astype(int), 0, h - 1)
    level = tip.pin_level * assets["illum"][cy, cx] * lat["bright"][None]
    scale = 1 << _SHIFT
    centres = np.rint(ell["centre"] * scale).astype(np.int64)
    axes = np.rint(ell["axes"] * scale).astype(np.int64)
    angles = ell["angle"]
    # Only pins whose ellipse can touch the frame are drawn.
    reach = ell["axes"][..., 0] + 2
    visible = (
        (ell["centre"][..., 0] > -reach)
        & (ell["centre"][..., 0] < w + reach)
        & (ell["centre"][..., 1] > -reach)
        & (ell["centre"][..., 1] < h + reach)
    )

    out = np.empty((b, h, w), np.uint8)
    noise_pos, noise_neg = assets["noise_pos"], assets["noise_neg"]
    block, c = tip.thresh
    for i in range(b):
        canvas = cv2.convertScaleAbs(assets["background"], alpha=float(gains[i]))
        lv = np.clip(level[i] * gains[i], 0, 255)
        vis = visible[i]
        for (x, y), (ma, mi), t, level_i in zip(
            centres[i, vis].tolist(), axes[i, vis].tolist(), angles[i, vis].tolist(), lv[vis].tolist()
        ):
            cv2.ellipse(canvas, (x, y), (ma, mi), t, 0, 360, level_i, -1, cv2.LINE_AA, _SHIFT)
        if tip.blur_px > 0:
            canvas = gaussian_blur(canvas, tip.blur_px)
        ox, oy = offsets[i]
        grey = cv2.subtract(
            cv2.add(canvas, noise_pos[bank[i], oy : oy + h, ox : ox + w]), noise_neg[bank[i], oy : oy + h, ox : ox + w]
        )
        if raw:
            out[i] = grey
            continue
        binary = adaptive_threshold(grey, block, c)
        out[i] = cv2.bitwise_and(binary, assets["mask"])
    return out
