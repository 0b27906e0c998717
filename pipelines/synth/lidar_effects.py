"""Where a real spinning lidar's sweep differs from a ray cast: lost returns, mirror ghosts, clutter.

Both layouts' sensors (nuscenes/lidar.py's HDL-32E, semantickitti/lidar.py's HDL-64E) pass their cast rays through here.

- **Lost returns** (``detected``): a return comes back when the received power clears the detector's
  threshold. The power falls with the square of the range and with the cosine of the incidence (a
  grazed road at 40 m returns little), grows with the surface's reflectance at 905 nm (dark paint and
  asphalt little; leaves, whatever their visible colour, a lot), and specular surfaces (car paint and
  glass) send most of the beam away unless it meets them head on. Detection is a soft threshold on
  the log power, so far and dark returns thin out rather than stop at one range.
- **Mirror ghosts** (``mirror_ghosts``): a beam that meets wet asphalt (or a window) at a grazing angle
  bounces off it and returns from whatever the reflected beam meets; the sensor places that point
  along the original beam at the total path length, so below the road: the mirror image of a car or a
  facade. A small share of road returns, more when it rains (``GHOST_RATE``); where the reflected beam
  meets nothing, the return is lost. SemanticKITTI labels such points ``outlier``.
- **Clutter** (``clutter_ranges``): raindrops and dust return early, mostly within a few metres of the
  sensor (ranges drawn from an exponential with a 3 m scale past 1.5 m), some anywhere along the beam.

Injected returns are flagged 1 in the hidden truth; its third column says which effect made them
(``EFFECT_CLUTTER``, ``EFFECT_GHOST``).
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

EFFECT_NONE, EFFECT_CLUTTER, EFFECT_GHOST = 0, 1, 2
GHOST_RATE = {"clear": 0.0008, "rain": 0.006, "dust": 0.0015}  # of the road's returns, by weather
REFERENCE_RANGE = 20.0  # metres: the power scale's unit range
DETECTION_POWER = 0.005  # half the returns of this received power (reflectance x cos at 20 m) come back
DETECTION_STEEPNESS = 2.0  # the soft threshold's exponent in power
NEAR_CLUTTER_SHARE = 0.7  # of the clutter: within a few metres of the sensor


def reflectance(albedo: np.ndarray, foliage: np.ndarray) -> np.ndarray:
    """(N, 3) visible albedo, (N,) leaves -> (N,) reflectance at the lidar's near infrared."""
    lum = albedo @ np.array([0.3, 0.59, 0.11])
    return np.where(foliage, np.maximum(0.08 + 0.9 * lum, 0.45), 0.08 + 0.9 * lum)


def detected(
    t: np.ndarray,
    albedo: np.ndarray,
    cos_inc: np.ndarray,
    specular: np.ndarray,
    foliage: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """(N,) ranges (inf: no hit), albedos (N, 3), |cos| of the incidence, specular and leaf flags -> (N,)
    bool: the return comes back (drawn once per ray)."""
    diffuse = reflectance(albedo, foliage) * cos_inc
    diffuse = np.where(specular, 0.35 * diffuse + np.where(cos_inc > 0.95, 0.5, 0.0), diffuse)
    with np.errstate(divide="ignore", invalid="ignore"):
        power = diffuse * (REFERENCE_RANGE / t) ** 2
        p = 1.0 / (1.0 + (DETECTION_POWER / np.maximum(power, 1e-12)) ** DETECTION_STEEPNESS)
    return np.isfinite(t) & (rng.random(len(t)) < p)


def clutter_ranges(far: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N,) the range each clutter return may not exceed (its beam's hit, or a cap) -> (N,) ranges."""
    cap = np.maximum(far, 1.6)
    near = 1.5 + rng.exponential(3.0, len(far))
    anywhere = rng.uniform(1.5, cap)
    # a drop beyond the beam's surface is hidden behind it: that beam's clutter lies anywhere before it
    return np.where((rng.random(len(far)) < NEAR_CLUTTER_SHARE) & (near < cap), near, anywhere)


def mirror_ghosts(
    caster,
    origin: np.ndarray,
    dirs: np.ndarray,
    t: np.ndarray,
    normal: np.ndarray,
    mirror: np.ndarray,
    rate: float,
    dynamic,
    max_range: float,
    rng: np.random.Generator,
) -> Tuple[np.ndarray, np.ndarray]:
    """Which of the (N,) rays bounce: ``mirror`` marks the rays that hit a reflecting surface (the road),
    of which a share ``rate`` (the grazing ones likelier) reflect about the surface ``normal`` (N, 3)
    from the hit at ``t`` (N,) along unit ``dirs`` (N, 3) from ``origin`` (3,) (world frame).
    Returns (rays (M,) indices, total path length (M,): inf where the reflected beam met nothing)."""
    cos = np.abs(np.einsum("ij,ij->i", dirs, normal))
    p = rate * 2.0 * (1.0 - np.clip(cos, 0.0, 1.0))  # grazing beams reflect, steep ones scatter
    rays = np.flatnonzero(mirror & np.isfinite(t) & (rng.random(len(t)) < p))
    if len(rays) == 0:
        return rays, np.zeros(0)
    d = dirs[rays]
    n = normal[rays]
    bounce = d - 2.0 * np.einsum("ij,ij->i", d, n)[:, None] * n
    start = origin + d * t[rays, None] + n * 0.01  # just off the reflector
    second = caster.cast(start, bounce, dynamic).t
    total = t[rays] + second
    total[~np.isfinite(second) | (total > max_range)] = np.inf
    return rays, total
