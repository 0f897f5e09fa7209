"""The simulated fingertip: its parameters, its pin lattice and its contact mechanics.

A TacTip is a hemispherical skin of radius ``R`` whose inside carries ~330 pins with white tips; a camera
below the dome films the tips. Here a fingertip is a :class:`Fingertip` (every physical, camera and
lighting parameter, JSON-serialisable) and a contact is a pose row
``(pose_z, pose_Rx, pose_Ry, shear_x, shear_y, shear_Rz)`` of a flat rigid indenter.

Contact model (stated with its constants in docs/sim.md):

* indentation ``delta = max(z + contact_offset, 0)``; surface normal ``n = Rot_x(Rx) Rot_y(Ry) e_z``;
* Hertz sphere-on-flat: contact radius ``a = sqrt(R delta)``, normal force ``Fz = 4/3 E* sqrt(R) delta^1.5``
  (= 4/3 E* a delta, so it rises with depth and contact area); surface displacement along ``-n`` is the
  Hertz one, ``delta - r^2/2R`` inside the contact and the Boussinesq tail outside;
* the gel is incompressible: the displaced cap volume bulges the free skin outwards;
* tangential slide ``s`` (in the contact plane) with Cattaneo-Mindlin stick/slip: stiffness
  ``k_t = 8 G a``, load ``Q = mu Fz [1 - (1 - min(k_t |s| / 1.5 mu Fz, 1))^1.5]``; the skin in contact moves
  by ``Q / k_t``;
* twist ``shear_Rz`` the same way with torsional stiffness ``16/3 G a^3`` and the full-slip torque
  ``3 pi/16 mu Fz a``;
* every pin hangs ``pin_depth`` inside the skin along the local normal; in contact the skin's normals all
  turn to ``n`` and the pins follow a share ``pin_coupling`` of that turn (the gel holds them back), so
  their tips splay apart; outside the contact the turn, slide and twist
  relax as ``exp(-(r - a) / l)`` with ``l = strain_spread * a + skin_thickness``: the skin's bending
  stiffness spreads Hertz's edge singularity, so pins crowd at the contact edge but do not cross;
* the skin is glued to the base ring: all motion fades to zero over the 15 deg above it.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

SIM_MODEL_VERSION = "1"

# The pose a frame is rendered for, in the Bristol layout's column names and order.
POSE_COLUMNS: tuple[str, ...] = ("pose_z", "pose_Rx", "pose_Ry", "shear_x", "shear_y", "shear_Rz")
FORCE_COLUMNS: tuple[str, ...] = ("force_x", "force_y", "force_z")

# Sampling ranges of the real sets (dexterousrobot/tactile_data_shear): [x, y, z, Rx, Ry, Rz].
POSE_LLIMS = (0.0, 0.0, 0.5, -25.0, -25.0, 0.0)
POSE_ULIMS = (0.0, 0.0, 6.0, 25.0, 25.0, 0.0)
SHEAR_LLIMS = (-5.0, -5.0, 0.0, 0.0, 0.0, -5.0)
SHEAR_ULIMS = (5.0, 5.0, 0.0, 0.0, 0.0, 5.0)

# The skin is glued to the base ring CLAMP_BASE_DEG below the outermost pins; motion fades over CLAMP_DEG.
CLAMP_BASE_DEG = 12.0
CLAMP_DEG = 15.0

# Force labels carry the noise of a force/torque sensor (N, one sigma).
FORCE_NOISE_N = 0.02


class SimError(ValueError):
    """A simulator input that cannot be used (bad parameters, poses or arguments)."""


class Fingertip(BaseModel):
    """Everything that makes one simulated TacTip fingertip what it is. ``sensor.json`` holds one."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")  # a folder name
    seed: int | None = None  # the generation seed it was drawn from (provenance only)
    model_version: str = SIM_MODEL_VERSION

    # Skin and pin lattice.
    skin_radius_mm: float = Field(gt=5, lt=60)  # R, outer radius of the hemispherical skin
    pin_depth_mm: float = Field(gt=0.5, lt=8)  # skin thickness + pin length: tips sit at R - pin_depth
    pin_rings: int = Field(ge=3, le=16)  # hexagonal rings around the centre pin: 1 + 3 k (k + 1) pins
    dome_angle_deg: float = Field(gt=30, lt=85)  # polar angle of the outermost ring
    ring_blend_start: float = Field(ge=0, le=1)  # rings beyond this fraction turn from hexagons into circles
    lattice_rotation_deg: float
    lattice_jitter_deg: float = Field(ge=0, lt=2)  # moulding irregularity of pin positions (sd)
    pin_radius_mm: float = Field(gt=0.1, lt=3)
    pin_radius_jitter: float = Field(ge=0, lt=0.3)  # relative sd across pins
    missing_pins: tuple[int, ...] = ()  # pins torn off: not rendered
    dead_pins: tuple[int, ...] = ()  # pins with worn paint: rendered dim

    # Mechanics.
    contact_modulus_mpa: float = Field(gt=0.005, lt=5)  # E*, effective Hertz modulus of skin + gel
    shear_modulus_mpa: float = Field(gt=0.0005, lt=2)  # G, effective tangential modulus (skin sliding on gel)
    friction: float = Field(gt=0.05, lt=3)  # mu, skin-indenter Coulomb friction
    contact_offset_mm: float = Field(gt=-1, lt=1)  # where the indenter really touches relative to z = 0
    bulge: float = Field(ge=0, lt=2)  # share of the indented gel volume that bulges the free skin
    strain_spread: float = Field(gt=0.1, lt=5)  # relaxation length outside the contact, in contact radii
    skin_thickness_mm: float = Field(gt=0.1, lt=5)  # adds to the relaxation length (bending of the skin)
    pin_coupling: float = Field(gt=0, le=1)  # share of the skin's rotation the pins follow (the gel holds them)

    # Camera (OpenCV fisheye model, pixels of the processed crop).
    frame_width: int = Field(ge=64, le=2048)
    frame_height: int = Field(ge=64, le=2048)
    camera_distance_mm: float = Field(gt=0, lt=60)  # camera centre below the dome's base plane
    focal_px: float = Field(gt=10, lt=5000)
    aspect: float = Field(gt=0.8, lt=1.25)  # fy / fx
    principal_offset_px: tuple[float, float]  # principal point relative to the crop centre
    camera_tilt_deg: tuple[float, float]  # camera misalignment about its x and y axes
    distortion: tuple[float, float, float, float]  # fisheye k1..k4

    # Lighting and the raw -> processed step.
    background_level: float = Field(ge=0, le=255)  # dark skin between pins
    pin_level: float = Field(gt=0, le=255)  # lit pin tip at the centre
    vignetting: float = Field(ge=0, lt=1)  # brightness lost at the rim
    light_gradient: tuple[float, float]  # (strength, direction deg): LEDs not evenly bright
    rim_level: float = Field(ge=0, le=255)  # light scattered by the skin's rim
    rim_glints: tuple[tuple[float, float, float], ...] = ()  # (angle deg, width deg, level): LED reflections
    blur_px: float = Field(ge=0, lt=6)  # optics + focus, Gaussian sigma
    noise_level: float = Field(ge=0, lt=40)  # camera noise, grey levels sd
    exposure_jitter: float = Field(ge=0, lt=0.5)  # frame-to-frame gain sd
    thresh: tuple[int, int]  # adaptive threshold [block, C] of the raw -> processed step
    circle_mask_radius: float = Field(gt=10)

    @field_validator("thresh")
    @classmethod
    def _thresh_ok(cls, v):
        if v[0] < 3 or v[0] % 2 == 0:
            raise ValueError(f"adaptive threshold block must be odd and >= 3, got {v[0]}")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> Fingertip:
        if self.pin_depth_mm >= self.skin_radius_mm * 0.5:
            raise ValueError("pin_depth_mm must be well inside the skin radius")
        n = self.n_pins
        bad = [i for i in (*self.missing_pins, *self.dead_pins) if not 0 <= i < n]
        if bad:
            raise ValueError(f"pin indices {bad} outside 0..{n - 1}")
        return self

    @property
    def n_pins(self) -> int:
        return 1 + 3 * self.pin_rings * (self.pin_rings + 1)

    def to_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, path: str | Path) -> Fingertip:
        try:
            raw = json.loads(Path(path).read_text())
            if not isinstance(raw, dict):
                raise ValueError("expected a JSON object")
            # sensor.json also carries derived values and provenance beside the parameters.
            raw = {k: v for k, v in raw.items() if k not in ("derived", "generator")}
            return cls.model_validate(raw)
        except (OSError, ValueError) as e:
            raise SimError(f"{path}: not a fingertip description ({e})") from None


# --------------------------------------------------------------------------------------------------------
# The pin lattice.


@lru_cache(maxsize=16)
def pin_lattice(tip: Fingertip) -> dict[str, np.ndarray]:
    """Rest geometry of the pins, the missing ones removed: unit directions, radii, brightness factors."""
    rings = tip.pin_rings
    rho, phi = [0.0], [0.0]
    for k in range(1, rings + 1):
        # Hexagonal rings inside, circles towards the rim; a linear ramp over several rings keeps the
        # radial gap at the hexagon's corners (where a circle lies inside it) from closing.
        w = float(np.clip((k / rings - tip.ring_blend_start) / max(1e-6, 1.0 - tip.ring_blend_start), 0, 1))
        corners = k * np.exp(1j * np.pi / 3 * np.arange(7))
        j = np.arange(k) / k
        hexagon = np.concatenate([corners[m] + (corners[m + 1] - corners[m]) * j for m in range(6)])
        # The circle keeps the hexagon's mean radius, so blended rings stay evenly spaced.
        circle = np.abs(hexagon).mean() * np.exp(2j * np.pi * np.arange(6 * k) / (6 * k))
        p = (1 - w) * hexagon + w * circle
        rho.extend(np.abs(p).tolist())
        phi.extend(np.angle(p).tolist())
    rho_outer = max(rho)
    rng = np.random.default_rng(_stable_seed(tip))
    n = len(rho)
    theta = np.radians(tip.dome_angle_deg) * np.asarray(rho) / rho_outer
    theta = np.abs(theta + np.radians(tip.lattice_jitter_deg) * rng.standard_normal(n))
    phi = np.asarray(phi) + np.radians(tip.lattice_rotation_deg)
    phi = phi + np.radians(tip.lattice_jitter_deg) * rng.standard_normal(n) / np.maximum(np.sin(theta), 0.05)
    u = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    radius = tip.pin_radius_mm * np.clip(1 + tip.pin_radius_jitter * rng.standard_normal(n), 0.6, 1.4)
    bright = np.clip(1 + 0.06 * rng.standard_normal(n), 0.8, 1.2)
    bright[list(tip.dead_pins)] *= 0.35
    keep = np.ones(n, bool)
    keep[list(tip.missing_pins)] = False
    return {"u": u[keep], "radius": radius[keep], "bright": bright[keep], "index": np.flatnonzero(keep)}


def _stable_seed(tip: Fingertip) -> int:
    """A seed from the fingertip's own parameters, so a sensor.json alone reproduces its frames.

    The pin radius is left out: calibrating it must not re-draw the lattice's irregularities.
    """
    import hashlib

    params = tip.model_dump(mode="json", exclude={"pin_radius_mm"})
    return int.from_bytes(hashlib.sha256(json.dumps(params, sort_keys=True).encode()).digest()[:8], "little")


# --------------------------------------------------------------------------------------------------------
# Poses and contact mechanics.


def sample_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    """``(n, 6)`` contact poses over the real sets' ranges, in :data:`POSE_COLUMNS` order.

    As the real collections (``sample_disk: true``): tilt uniform in the disk of radius 25 deg, slide
    uniform in the disk of radius 5 mm; depth uniform in [0.5, 6] mm, twist uniform in [-5, 5] deg.
    """
    if n < 0:
        raise SimError(f"number of poses must be >= 0, got {n}")
    z = rng.uniform(POSE_LLIMS[2], POSE_ULIMS[2], n)
    tr, ta = POSE_ULIMS[3] * np.sqrt(rng.uniform(0, 1, n)), rng.uniform(0, 2 * np.pi, n)
    sr, sa = SHEAR_ULIMS[0] * np.sqrt(rng.uniform(0, 1, n)), rng.uniform(0, 2 * np.pi, n)
    rz = rng.uniform(SHEAR_LLIMS[5], SHEAR_ULIMS[5], n)
    return np.stack([z, tr * np.cos(ta), tr * np.sin(ta), sr * np.cos(sa), sr * np.sin(sa), rz], 1)


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim == 1:
        poses = poses[None]
    if poses.ndim != 2 or poses.shape[1] != len(POSE_COLUMNS):
        raise SimError(f"poses must be (N, 6) rows of {', '.join(POSE_COLUMNS)}; got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise SimError("poses contain NaN or infinite values")
    return poses


def contact_frames(poses: np.ndarray) -> np.ndarray:
    """``(B, 3, 3)`` contact frames; columns are the tilted x, y axes and the indenter normal ``n``."""
    rx, ry = np.radians(poses[:, 1]), np.radians(poses[:, 2])
    cx, sx, cy, sy = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry)
    one, zero = np.ones_like(rx), np.zeros_like(rx)
    rot_x = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cx, -sx], -1), np.stack([zero, sx, cx], -1)], 1)
    rot_y = np.stack([np.stack([cy, zero, sy], -1), np.stack([zero, one, zero], -1), np.stack([-sy, zero, cy], -1)], 1)
    return rot_x @ rot_y


def _stick_slip(k: np.ndarray, disp: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Cattaneo-Mindlin load for stiffness ``k``, imposed displacement ``disp >= 0`` and full-slip ``limit``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(limit > 0, np.minimum(k * disp / (1.5 * limit), 1.0), 1.0)
    return limit * (1.0 - (1.0 - x) ** 1.5)


def contact_mechanics(tip: Fingertip, poses: np.ndarray) -> dict[str, np.ndarray]:
    """Per pose: indentation, contact radius, normal load, tangential load vector and the skin's stick motion."""
    poses = _check_poses(poses)
    R, E, G, mu = tip.skin_radius_mm, tip.contact_modulus_mpa, tip.shear_modulus_mpa, tip.friction
    delta = np.maximum(poses[:, 0] + tip.contact_offset_mm, 0.0)
    a = np.sqrt(R * delta)
    fz = 4.0 / 3.0 * E * math.sqrt(R) * delta**1.5  # MPa * mm^2 = N
    slide = poses[:, 3:5]
    s = np.hypot(slide[:, 0], slide[:, 1])
    k_t = 8.0 * G * a  # N / mm
    q = _stick_slip(k_t, s, mu * fz)
    with np.errstate(divide="ignore", invalid="ignore"):
        direction = np.where(s[:, None] > 0, slide / s[:, None], 0.0)
        stick = np.where(k_t > 0, q / k_t, 0.0)  # how far the skin in contact really moved (mm)
    twist = np.radians(poses[:, 5])
    k_r = 16.0 / 3.0 * G * a**3  # N mm / rad
    torque = _stick_slip(k_r, np.abs(twist), 3 * math.pi / 16 * mu * fz * a) * np.sign(twist)
    with np.errstate(divide="ignore", invalid="ignore"):
        twist_stick = np.where(k_r > 0, torque / k_r, 0.0)
    return {
        "delta": delta,
        "a": a,
        "fz": fz,
        "q": q,
        "direction": direction,
        "stick": stick,
        "torque": torque,
        "twist_stick": twist_stick,
    }


def contact_forces(tip: Fingertip, poses: np.ndarray) -> np.ndarray:
    """Noise-free ``(B, 3)`` forces ``(Fx, Fy, Fz)`` in N in the contact frame.

    ``Fz`` is the normal load; ``(Fx, Fy)`` the tangential load along the tilted x/y axes, with the sign of
    the slide that causes it.
    """
    m = contact_mechanics(tip, poses)
    return np.stack([m["q"] * m["direction"][:, 0], m["q"] * m["direction"][:, 1], m["fz"]], 1)


def force_bounds(tip: Fingertip) -> tuple[list[float], list[float]]:
    """Declared ``(force_llims, force_ulims)`` for ``[Fx, Fy, Fz]``: the extremes over the sampled pose space."""
    deepest = np.array([[POSE_ULIMS[2], 0, 0, SHEAR_ULIMS[0], 0, 0]])
    m = contact_mechanics(tip, deepest)
    ft = float(m["q"][0]) + 4 * FORCE_NOISE_N
    fz = float(m["fz"][0]) + 4 * FORCE_NOISE_N
    ft, fz = math.ceil(ft * 10) / 10, math.ceil(fz * 10) / 10
    return [-ft, -ft, 0.0], [ft, ft, fz]


def _rotate(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of ``v (B, N, 3)`` about unit ``axis (B, 1, 3)`` by ``angle (B, N)``."""
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    return v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, -1, keepdims=True) * (1 - c)


def deform_pins(tip: Fingertip, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Pin tip positions ``(B, N, 3)`` (mm, sensor frame) and their pointing normals ``(B, N, 3)``."""
    poses = _check_poses(poses)
    lat = pin_lattice(tip)
    R, h = tip.skin_radius_mm, tip.pin_depth_mm
    m = contact_mechanics(tip, poses)
    frames = contact_frames(poses)
    n = frames[:, :, 2][:, None, :]  # (B, 1, 3)
    u = lat["u"][None]  # (1, N, 3)
    a = m["a"][:, None]
    delta = m["delta"][:, None]

    cos_psi = np.clip(np.sum(u * n, -1), -1.0, 1.0)
    psi = np.arccos(cos_psi)  # angle from the contact axis
    # Distance from the contact axis; past 90 deg the skin keeps going round, continue it arc-length-wise.
    r = np.where(psi <= np.pi / 2, R * np.sin(psi), R * (1 + psi - np.pi / 2))
    inside = r <= a
    with np.errstate(divide="ignore", invalid="ignore"):
        ar = np.where(r > 0, np.minimum(a / r, 1.0), 1.0)
        asin_ar = np.arcsin(ar)
        root = np.sqrt(np.maximum(r**2 - a**2, 0.0))
        # Hertz surface displacement along -n: flattened inside, Boussinesq tail outside.
        w_out = ((2 * a**2 - r**2) * asin_ar + a * root) / (np.pi * R)
        w = np.where(inside, delta - r**2 / (2 * R), w_out)
    # The skin is clamped to the sensor's base ring: motion fades out over the CLAMP_DEG above it.
    theta = np.arccos(np.clip(u[..., 2], -1.0, 1.0))
    t = np.clip((np.radians(tip.dome_angle_deg + CLAMP_BASE_DEG) - theta) / np.radians(CLAMP_DEG), 0.0, 1.0)
    clamp = t * t * (3 - 2 * t)
    w = np.where(a > 0, w, 0.0) * clamp
    # Outside the contact everything the contact imposes relaxes over the length l.
    length = tip.strain_spread * a + tip.skin_thickness_mm
    relax = np.where(inside, 1.0, np.exp(-np.maximum(r - a, 0.0) / length))
    relax = np.where(a > 0, relax, 0.0) * clamp
    # Pin normals: fully turned to n inside (the skin lies flat on the indenter), relaxing outside.
    psi_edge = np.arcsin(np.minimum(a / R, 1.0))
    turn = tip.pin_coupling * np.where(inside, psi * clamp, np.minimum(psi, psi_edge * relax))

    # Incompressible gel: the indented cap's volume pushes the free skin out, fading in from the contact edge.
    cap = np.pi * m["delta"] ** 2 * (3 * R - m["delta"]) / 3.0
    dome_area = 2 * np.pi * R**2 * (1 - math.cos(math.radians(tip.dome_angle_deg)))
    bulge = (tip.bulge * cap / dome_area)[:, None] * np.clip((r - a) / np.maximum(a, 1e-6), 0.0, 1.0) * clamp

    surface = R * u - w[..., None] * n + bulge[..., None] * u
    # Normal: slerp from the rest direction u towards n by the turn angle.
    sin_psi = np.sin(psi)
    with np.errstate(divide="ignore", invalid="ignore"):
        toward = np.where(sin_psi[..., None] > 1e-9, (n - cos_psi[..., None] * u) / sin_psi[..., None], 0.0)
    normal = np.cos(turn)[..., None] * u + np.sin(turn)[..., None] * toward

    # Tangential slide: the stuck skin moves with the indenter, the motion decays away from the contact.
    decay = relax
    slide = (frames[:, :, 0] * m["direction"][:, :1] + frames[:, :, 1] * m["direction"][:, 1:]) * m["stick"][:, None]
    move = decay[..., None] * slide[:, None, :]
    move = move - np.sum(move * normal, -1, keepdims=True) * normal  # stays on the skin surface
    surface = surface + move

    # Twist about the contact normal.
    angle = m["twist_stick"][:, None] * relax
    surface = _rotate(surface, n, angle)
    normal = _rotate(normal, n, angle)

    tips = surface - h * normal
    return tips, normal, m
