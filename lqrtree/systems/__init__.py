"""Registry of the systems the command line knows by name."""
from __future__ import annotations

from .base import Box, System, Tube
from .model import Model
from .pendulum import Pendulum


def _cart_pole(**params) -> System:
    from .cart_pole import CartPole
    return CartPole.from_params(params)


def _compass_gait(**params) -> System:
    from .compass_gait import CompassGait
    return CompassGait.from_params(params)


def _acrobot(**params) -> System:
    from .acrobot import Acrobot
    return Acrobot.from_params(params)


SYSTEMS = {"pendulum": lambda **params: Pendulum.from_params(params), "cart-pole": _cart_pole,
           "compass-gait": _compass_gait, "acrobot": _acrobot}


def get_system(name: str, **params) -> System:
    """The system registered under ``name``: its documented defaults, with ``params`` (constructor
    arguments, as :meth:`System.params` writes them) in their place (ValueError if unknown or bad)."""
    try:
        factory = SYSTEMS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown system {name!r} (choose from {', '.join(SYSTEMS)})") from None
    return factory(**params)


def register(name: str, factory) -> None:
    """Make ``factory(**params) -> System`` the system ``name`` of the command line and of tree
    files (e.g. ``register("acrobot", lambda **p: Acrobot.from_params(p))``)."""
    SYSTEMS[name] = factory


__all__ = ["Box", "Tube", "System", "Model", "Pendulum", "SYSTEMS", "get_system", "register"]
