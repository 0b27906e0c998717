"""The synthetic world's skies and what the camera adds: clouds, overcast, haze, overexposure, glare.

A scene draws one `SkyStyle` for its lighting (``draw_sky_style``), from its own random stream so that
the street itself does not change with it. ``sky_radiance`` gives the linear RGB of rays that leave the
scene; ``atmosphere`` blends the surfaces that rays hit towards the haze colour with distance (aerial
perspective); ``camera_response`` applies the sun's glare (a disc and a halo that veil the whole image)
and the exposure, before the sensor clips. The kinds, by lighting:

- ``clear``: the horizon-to-zenith gradient;
- ``clouds``: a cloud deck over it (value-noise clouds projected on a plane above the camera, so they
  crowd towards the horizon), white by day, lit pink and grey at dusk, faintly lit by the city at night;
- ``overcast_white`` / ``overcast_grey``: a near-uniform bright or dull cloud cover;
- ``haze``: a whitened horizon, and surfaces fading into it with distance;
- ``overexposed``: an exposure the sky cannot take: it clips to white, as do sunlit walls.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

SKY_KINDS = {
    "day": ("clear", "clouds", "overcast_white", "overcast_grey", "haze", "overexposed"),
    "dusk": ("clear", "clouds", "overcast_grey", "haze"),
    "night": ("clear", "clouds", "overcast_grey"),
}
# (horizon, zenith) linear RGB per lighting: the clear sky
_GRADIENT = {
    "day": ((0.75, 0.83, 0.95), (0.25, 0.45, 0.85)),
    "dusk": ((0.95, 0.55, 0.3), (0.2, 0.18, 0.4)),
    "night": ((0.03, 0.035, 0.06), (0.005, 0.007, 0.02)),
}
_CLOUD = {"day": (0.92, 0.92, 0.95), "dusk": (0.85, 0.5, 0.45), "night": (0.05, 0.042, 0.04)}
_OVERCAST = {"overcast_white": (0.82, 0.84, 0.87), "overcast_grey": (0.42, 0.44, 0.47)}


@dataclass(frozen=True)
class SkyStyle:
    kind: str
    cover: float  # cloud cover, 0..1 (clouds)
    exposure: float  # gain before the sensor clips (overexposed: 1.3..1.8: the sky clips, most walls do not)
    visibility: float  # metres: the aerial perspective's e-folding distance
    glare: float  # strength of the sun's halo
    offset: Tuple[float, float, float]  # where the cloud noise is sampled

    def to_dict(self) -> dict:
        return {
            "kind": self.kind,
            "cover": round(self.cover, 3),
            "exposure": round(self.exposure, 3),
            "visibility": round(self.visibility, 1),
            "glare": round(self.glare, 3),
        }


def draw_sky_style(lighting: str, rng: np.random.Generator) -> SkyStyle:
    kind = str(rng.choice(SKY_KINDS[lighting]))
    cover = float(rng.uniform(0.35, 0.65))
    exposure = float(rng.uniform(1.3, 1.8)) if kind == "overexposed" else 1.0
    visibility = float(rng.uniform(250.0, 450.0)) if kind == "haze" else float(rng.uniform(2000.0, 4000.0))
    glare = float(rng.uniform(0.3, 0.8)) if lighting != "night" else 0.0
    offset = tuple(float(v) for v in rng.uniform(0, 100, 3))
    return SkyStyle(kind, cover, exposure, visibility, glare, offset)


def _lattice_hash(cell: np.ndarray) -> np.ndarray:
    h = np.sin(cell @ np.array([12.9898, 78.233, 37.719])) * 43758.5453
    return h - np.floor(h)


def value_noise(p: np.ndarray) -> np.ndarray:
    """(N, 3) points -> (N,) smooth value noise in [0, 1): lattice values blended with smoothstep."""
    base = np.floor(p)
    f = p - base
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p))
    for corner in np.ndindex(2, 2, 2):
        c = np.asarray(corner, float)
        w = np.prod(np.where(c > 0, f, 1 - f), axis=1)
        out += w * _lattice_hash(base + c)
    return out


def fbm(p: np.ndarray, octaves: int = 4) -> np.ndarray:
    """(N, 3) -> (N,) fractal value noise in about [0, 1)."""
    out, amp, total = np.zeros(len(p)), 0.5, 0.0
    for _ in range(octaves):
        out += amp * value_noise(p)
        total += amp
        p = p * 2.03 + 17.0
        amp *= 0.5
    return out / total


def _smoothstep(a: float, b: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def haze_colour(lighting: str) -> np.ndarray:
    horizon = np.asarray(_GRADIENT[lighting][0])
    return 0.6 * horizon + 0.4 * horizon.mean()


def sky_radiance(dirs: np.ndarray, lighting: str, style: SkyStyle) -> np.ndarray:
    """(N, 3) unit world directions (z up) -> (N, 3) linear RGB of the sky there."""
    horizon, zenith = (np.asarray(c) for c in _GRADIENT[lighting])
    z = dirs[:, 2]
    spread = 1.2 if style.kind == "haze" else 2.5  # haze pales a wider band above the horizon
    elev = np.clip(z * spread, 0.0, 1.0)[:, None]
    if style.kind == "haze":
        horizon = haze_colour(lighting) * 1.05
    sky = horizon * (1 - elev) + zenith * elev
    if style.kind in _OVERCAST:
        grey = np.asarray(_OVERCAST[style.kind]) * (
            0.2 if lighting == "night" else (0.8 if lighting == "dusk" else 1.0)
        )
        mottle = fbm(dirs * 2.0 + np.asarray(style.offset), 3)[:, None]
        sky = grey * (0.93 + 0.14 * mottle) * (1 - 0.15 * elev)
    elif style.kind == "clouds":
        # a deck at unit height: rays far from the zenith meet it far away, so clouds crowd the horizon
        up = np.maximum(z, 0.05)[:, None]
        deck = np.concatenate([dirs[:, :2] / up * 0.7, np.zeros((len(dirs), 1))], axis=1) + np.asarray(style.offset)
        density = _smoothstep(1.0 - style.cover - 0.04, 1.0 - style.cover + 0.12, fbm(deck, 3))
        density *= _smoothstep(0.0, 0.08, z)  # the deck thins out at the horizon
        shade = 0.75 + 0.25 * fbm(deck * 1.7 + 5.0, 2)  # brighter tops, greyer bases
        cloud = np.asarray(_CLOUD[lighting]) * shade[:, None]
        sky = sky * (1 - density[:, None]) + cloud * density[:, None]
    return sky


def atmosphere(colour: np.ndarray, distance: np.ndarray, lighting: str, style: SkyStyle) -> np.ndarray:
    """(N, 3) linear colours of surfaces at (N,) distances -> the same seen through the haze."""
    t = np.exp(-np.asarray(distance) / style.visibility)[:, None]
    return colour * t + haze_colour(lighting) * (1 - t)


def camera_response(
    colour: np.ndarray, dirs: np.ndarray, hit: np.ndarray, sun: np.ndarray, style: SkyStyle
) -> np.ndarray:
    """(N, 3) linear colours, (N, 3) ray directions, (N,) whether a surface was hit and the sun's unit
    direction -> the colours with the sun's disc, its halo and the exposure (not yet clipped)."""
    out = colour
    if style.glare > 0 and sun[2] > -0.02:
        cos = np.clip(dirs @ sun, -1.0, 1.0)
        angle = np.arccos(cos)
        halo = style.glare * np.exp(-angle / 0.12)  # veiling glare: the sky and, weaker, whatever is in front
        out = out + (halo * np.where(hit, 0.35, 1.0))[:, None] * np.array([1.0, 0.95, 0.85])
        disc = (angle < np.deg2rad(0.8)) & ~hit
        out = np.where(disc[:, None], 4.0, out)
    return out * style.exposure
