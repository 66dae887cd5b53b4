"""Methods, one folder each (ARCHITECTURE.md): `get(name)` returns its `base.Method`."""

from __future__ import annotations

NAMES = ("msmar",)  # the baselines of DESIGN.md §3.6 are not implemented yet


def get(name: str):
    """The Method called `name`; ValueError naming the allowed ones otherwise."""
    if name == "msmar":
        from msmar_jax.methods.msmar import METHOD

        return METHOD
    raise ValueError(f"method={name!r} must be one of {', '.join(NAMES)}")
