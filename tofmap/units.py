"""Units accepted in navdata headers and their conversion to tofmap's internal SI units.

Internal units (see docs/conventions.md): s, m, m/s, m/s², rad, rad/s, T (magnetic flux density).
A value in unit U is converted by ``si = value * scale + offset``.
"""
from __future__ import annotations

import math

import numpy as np

STANDARD_GRAVITY = 9.80665  # m/s² per g


def wrap_angle(a):
    """Angle(s) in radians wrapped into (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)

#: unit spelling -> (SI unit, scale); every spelling is lower-case, compared case-insensitively
UNITS: dict[str, tuple[str, float]] = {
    # time
    "s": ("s", 1.0), "ms": ("s", 1e-3), "us": ("s", 1e-6), "ns": ("s", 1e-9),
    # length
    "m": ("m", 1.0), "cm": ("m", 1e-2), "mm": ("m", 1e-3),
    # velocity
    "m/s": ("m/s", 1.0), "cm/s": ("m/s", 1e-2), "mm/s": ("m/s", 1e-3),
    # acceleration
    "m/s2": ("m/s2", 1.0), "m/s^2": ("m/s2", 1.0), "mm/s2": ("m/s2", 1e-3), "mm/s^2": ("m/s2", 1e-3),
    "g": ("m/s2", STANDARD_GRAVITY), "mg": ("m/s2", STANDARD_GRAVITY * 1e-3),
    # angle
    "rad": ("rad", 1.0), "mrad": ("rad", 1e-3), "deg": ("rad", math.pi / 180.0),
    "mdeg": ("rad", math.pi / 180.0 * 1e-3),
    # angular rate
    "rad/s": ("rad/s", 1.0), "deg/s": ("rad/s", math.pi / 180.0), "mdeg/s": ("rad/s", math.pi / 180.0 * 1e-3),
    # magnetic flux density
    "t": ("T", 1.0), "mt": ("T", 1e-3), "ut": ("T", 1e-6), "nt": ("T", 1e-9),
    "g_mag": ("T", 1e-4), "gauss": ("T", 1e-4), "mgauss": ("T", 1e-7),
    # dimensionless
    "": ("1", 1.0), "-": ("1", 1.0), "1": ("1", 1.0), "%": ("1", 1e-2),
}

#: a column declared with this unit holds text and is kept as strings
TEXT_UNIT = "text"


def known_units() -> list[str]:
    """The unit spellings accepted in a navdata header, for error messages."""
    return sorted(u for u in UNITS if u) + [TEXT_UNIT]


def si_scale(unit: str) -> tuple[str, float]:
    """Return (SI unit, scale) for a unit spelling; raises KeyError for an unknown unit."""
    return UNITS[unit.strip().lower()]
