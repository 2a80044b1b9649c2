"""The model families by name: ``arx``, ``narx``, ``tf`` and ``ss``."""

from __future__ import annotations

from tikf.errors import ConfigError
from tikf.sysid.families.arx import ARX
from tikf.sysid.families.base import Family
from tikf.sysid.families.narx import NARX
from tikf.sysid.families.ss import SS
from tikf.sysid.families.tf import TF

__all__ = ["ARX", "NARX", "SS", "TF", "Family", "REGISTRY", "make_family"]

REGISTRY = {"arx": ARX, "narx": NARX, "tf": TF, "ss": SS}


def make_family(family: str, **orders) -> Family:
    """An unfitted model of a family with its orders (see the family classes for the keywords)."""
    cls = REGISTRY.get(family)
    if cls is None:
        raise ConfigError(f"unknown model family {family!r}; known: {', '.join(REGISTRY)}")
    try:
        return cls(**orders)
    except TypeError as e:
        raise ConfigError(f"{family}: {e}") from None
