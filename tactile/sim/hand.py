"""Drawing fingertips: the five of a simulated hand, or as many varied ones as pretraining wants.

Each parameter of :class:`~tactile.sim.model.Fingertip` is drawn uniformly round a centre that matches
the real TacTips (``spread`` scales every half-width). The pin radius is then calibrated: real skins are
made, lit and thresholded so that pins come out a certain size, so the drawn fingertip's pin radius is
scaled until its median pin blob (256-px view, see :mod:`tactile.sim.realism`) hits an area drawn
within the real sets' range. Everything else (spacing, lighting, threshold) keeps its drawn value.
"""

from __future__ import annotations

import math

import numpy as np

from tactile.sim.model import Fingertip, SimError

# Median pin blob area (px at 256) the calibration aims at, drawn per fingertip: the real sets measure
# 42 (franka_tactip_1) and 46 (cr_tactip).
PIN_AREA_RANGE = (41.0, 45.5)


def _pin_radius_bound(kind: str) -> float:
    """The Fingertip field's own ``gt`` / ``lt`` for the pin radius, so the calibration and the model cannot drift apart."""
    return next(getattr(m, kind) for m in Fingertip.model_fields["pin_radius_mm"].metadata if getattr(m, kind, None))


# Just inside those bounds: the calibration never tries a radius the model would refuse.
_PIN_RADIUS_BOUNDS = (_pin_radius_bound("gt") * 1.001, _pin_radius_bound("lt") * 0.999)
# Contact states the calibration renders (pose rows): light to deep, straight and tilted.
_CALIBRATION_POSES = np.array(
    [[0.8, 0, 0, 0, 0, 0], [2.2, 10, -8, 2, 0, 0], [3.6, -12, 12, 0, -2, 2], [5.0, 15, 5, 0, 3, -3]]
)


def _spread(rng: np.random.Generator, centre: float, half: float, spread: float) -> float:
    return float(centre + half * spread * rng.uniform(-1.0, 1.0))


def random_fingertip(
    rng: np.random.Generator, sensor_id: str = "sim_tip", seed: int | None = None, spread: float = 1.0
) -> Fingertip:
    """Draw one plausible fingertip.

    ``spread = 1`` draws within the variation of real TacTips (what a hand's five fingertips span);
    larger values widen every range for "many simulated fingertips" pretraining (``spread >= 1.5`` also
    varies the ring count, hence pin count and spacing).
    """
    if not 0 <= spread <= 3:
        raise SimError(f"spread must be in [0, 3], got {spread}")
    u = lambda c, h: _spread(rng, c, h, spread)  # noqa: E731
    rings = 10 if spread < 1.5 else int(rng.integers(9, 12))
    n_pins = 1 + 3 * rings * (rings + 1)

    width = int(round(u(432, 13)))
    height = int(round(min(width, u(430, 10))))
    mask_r = 0.5 * width * u(1.01, 0.015)
    skin_r = u(20.0, 1.0)
    pin_depth = u(3.4, 0.4)
    dome = u(72.0, 3.0)
    tip_r = skin_r - pin_depth
    spacing = tip_r * math.radians(dome) / rings
    # Starting pin radius (~a quarter of the spacing); calibrate_pin_radius sets the final one.
    pin_radius = spacing * 0.2
    cam_d = u(17.0, 3.0)
    distortion = (u(-0.03, 0.02), u(0.0, 0.01), 0.0, 0.0)
    # Focal length that puts the outermost ring where the real sets have it (~0.9 of the half-width).
    outer_px = 0.5 * width * u(0.895, 0.02)
    theta_r = math.radians(dome)
    ray = math.atan2(tip_r * math.sin(theta_r), tip_r * math.cos(theta_r) + cam_d)
    focal = outer_px / (ray * (1 + distortion[0] * ray**2 + distortion[1] * ray**4))

    n_missing = int(rng.integers(0, 3 + int(2 * spread)))
    n_dead = int(rng.integers(0, 4 + int(3 * spread)))
    chosen = rng.choice(n_pins, size=n_missing + n_dead, replace=False)
    n_glints = int(rng.integers(2, 7))
    glints = tuple(
        (float(rng.uniform(0, 360)), float(rng.uniform(4, 16)), float(rng.uniform(40, 110))) for _ in range(n_glints)
    )
    block = int(round(u(61, 8))) | 1
    target_area = float(rng.uniform(*PIN_AREA_RANGE))
    tip = Fingertip(
        id=sensor_id,
        seed=seed,
        skin_radius_mm=skin_r,
        pin_depth_mm=pin_depth,
        pin_rings=rings,
        dome_angle_deg=dome,
        ring_blend_start=float(np.clip(u(0.5, 0.15), 0.0, 0.7)),
        lattice_rotation_deg=float(rng.uniform(0, 60)),
        lattice_jitter_deg=abs(u(0.25, 0.15)),
        pin_radius_mm=pin_radius,
        pin_radius_jitter=abs(u(0.05, 0.03)),
        missing_pins=tuple(sorted(int(i) for i in chosen[:n_missing])),
        dead_pins=tuple(sorted(int(i) for i in chosen[n_missing:])),
        contact_modulus_mpa=u(0.105, 0.02),
        shear_modulus_mpa=u(0.0125, 0.0035),
        friction=u(0.4, 0.08),
        contact_offset_mm=u(0.0, 0.15),
        bulge=u(0.45, 0.15),
        strain_spread=u(1.0, 0.2),
        skin_thickness_mm=u(1.2, 0.3),
        pin_coupling=u(0.5, 0.1),
        frame_width=width,
        frame_height=height,
        camera_distance_mm=cam_d,
        focal_px=focal,
        aspect=u(1.0, 0.02),
        principal_offset_px=(u(0.0, 5.0), u(0.0, 5.0)),
        camera_tilt_deg=(u(0.0, 1.5), u(0.0, 1.5)),
        distortion=distortion,
        background_level=u(20, 6),
        pin_level=min(255.0, u(185, 25)),
        vignetting=float(np.clip(u(0.3, 0.12), 0, 0.9)),
        light_gradient=(abs(u(0.08, 0.06)), float(rng.uniform(0, 360))),
        rim_level=u(80, 25),
        rim_glints=glints,
        blur_px=abs(u(1.3, 0.4)),
        noise_level=abs(u(2.0, 1.0)),
        exposure_jitter=abs(u(0.03, 0.02)),
        thresh=(max(block, 3), int(round(u(5, 1.5)))),
        circle_mask_radius=mask_r,
    )
    return calibrate_pin_radius(tip, target_area)


def calibrate_pin_radius(tip: Fingertip, target_area: float, tolerance: float = 0.75) -> Fingertip:
    """Scale the pin radius until the median pin blob over a few contact states is ``target_area`` px at 256."""
    from tactile.sim.realism import frame_statistics
    from tactile.sim.render import render_frames

    def area_of(radius: float) -> tuple[Fingertip, float]:
        t = tip.model_copy(update={"pin_radius_mm": radius})
        frames = render_frames(t, _CALIBRATION_POSES, rng=0)
        return t, float(np.median([frame_statistics(f)["pin_area"] for f in frames]))

    # Every radius tried stays inside the model's bounds: a fingertip drawn with small, dense pins (spread >= 1.5)
    # could step under them (rand_tip_1020 of seed 11 stepped to 0.090 mm and failed validation). A fingertip whose
    # steps all stayed inside draws as before: the first 500 of seed 11 and the hand's five are unchanged.
    lo, hi = _PIN_RADIUS_BOUNDS
    legal = lambda r: float(np.clip(r, lo, hi))  # noqa: E731

    # Secant steps on sqrt(area) against the radius (blob radius = pin radius + a blur margin).
    r0 = legal(tip.pin_radius_mm)
    tip, a0 = area_of(r0)
    r1 = legal(r0 * math.sqrt(target_area / max(a0, 1.0)))
    for _ in range(5):
        if abs(a0 - target_area) <= tolerance or r1 == r0:
            break
        tip, a1 = area_of(r1)
        if abs(a1 - target_area) <= tolerance or abs(math.sqrt(a1) - math.sqrt(a0)) < 1e-6:
            break
        r0, r1, a0 = r1, r1 + (math.sqrt(target_area) - math.sqrt(a1)) * (r1 - r0) / (math.sqrt(a1) - math.sqrt(a0)), a1
        r1 = legal(np.clip(r1, 0.5 * r0, 1.5 * r0))
    return Fingertip.model_validate(tip.model_dump())


def hand_fingertip(index: int, seed: int, spread: float = 1.0, prefix: str = "sim_tip") -> Fingertip:
    """Fingertip ``<prefix>_<index>`` of the hand drawn from ``seed``: its own stream, so it can be drawn alone."""
    return random_fingertip(np.random.default_rng([seed, index, 0]), f"{prefix}_{index}", seed=seed, spread=spread)


def hand_fingertips(n_sensors: int, seed: int, spread: float = 1.0, prefix: str = "sim_tip") -> list[Fingertip]:
    """The fingertips ``<prefix>_0 .. <prefix>_{n-1}`` of a hand drawn from ``seed`` (each from its own stream)."""
    if n_sensors < 1:
        raise SimError(f"need at least one sensor, got {n_sensors}")
    return [hand_fingertip(i, seed, spread, prefix) for i in range(n_sensors)]
