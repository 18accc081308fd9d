"""Renamed settings: the old keyword keeps working for one release with a DeprecationWarning."""

from __future__ import annotations

import sys
import warnings
from typing import Any

from mpc_casadi.core.errors import ValidationError


def resolve_renamed(
    owner: str, old: str, new: str, old_value: Any, new_value: Any, unset: Any = None
) -> Any:
    """Return the value of a renamed setting given under its old or its new name.

    Parameters
    ----------
    owner
        The settings class, for the messages (e.g. ``"MPCSettings"``).
    old, new
        The deprecated and the current name.
    old_value, new_value
        What was passed under each name (``unset`` when not passed).
    unset
        The marker of "not passed".

    Returns
    -------
    Any
        ``new_value``, or ``old_value`` (with a :class:`DeprecationWarning` naming ``new``).

    Raises
    ------
    ValidationError
        When both names are given.

    """
    if old_value is unset:
        return new_value
    if new_value is not unset:
        raise ValidationError(f"{owner}: give {new} only ({old} is its deprecated name), not both")
    warnings.warn(
        f"{owner}({old}=...) is deprecated, use {new}= (the old name goes in the next release)",
        DeprecationWarning,
        stacklevel=4,
    )
    return old_value


def add_renamed_property(cls: type, old: str, new: str) -> None:
    """Give ``cls`` a read-only attribute ``old`` that warns and returns ``new``."""

    def getter(self: Any) -> Any:
        if sys._getframe(1).f_globals.get("__name__") == "dataclasses":
            return None  # dataclasses.replace() copies every init argument: "not given"
        warnings.warn(
            f"{cls.__name__}.{old} is deprecated, use .{new}", DeprecationWarning, stacklevel=2
        )
        return getattr(self, new)

    getter.__doc__ = f"Deprecated name of :attr:`{new}`."
    setattr(cls, old, property(getter))
