"""Registry of the systems the command line knows by name."""
from __future__ import annotations

from .base import Box, System
from .pendulum import Pendulum


def _cart_pole() -> System:
    from .cart_pole import CartPole
    return CartPole()


def _compass_gait() -> System:
    from .compass_gait import CompassGait
    return CompassGait()


SYSTEMS = {"pendulum": Pendulum, "cart-pole": _cart_pole, "compass-gait": _compass_gait}


def get_system(name: str) -> System:
    """The system registered under ``name`` with its documented defaults (ValueError if unknown)."""
    try:
        factory = SYSTEMS[name]
    except KeyError:
        raise ValueError(f"unknown system {name!r} (choose from {', '.join(SYSTEMS)})") from None
    return factory()


__all__ = ["Box", "System", "Pendulum", "SYSTEMS", "get_system"]
