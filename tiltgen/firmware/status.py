"""The statuses of the emitted C, defined once: the header's enum ``<prefix>_status`` and the cffi
declarations are rendered from :class:`FirmwareStatus`, and :class:`~.build.CController` returns
its members."""

from __future__ import annotations

import enum

__all__ = ["FirmwareStatus", "c_enum"]


class FirmwareStatus(enum.IntEnum):
    """What an evaluate function of the firmware returns (C: ``<PREFIX>_<name>``), with the
    one-line description the header's enum carries (``doc``). A negative value means that no
    certified law was applied: ``u`` is the documented fallback, finite whatever x was."""

    OK = 0, "x is in the partition: u is its law"
    CERTIFIED_OUTSIDE = 1, "active-set search: x is beyond the box, u the QP's KKT-certified law"
    OUTSIDE = -1, "x in no region, or beyond the box with no QP solution or too far: fallback"
    NONFINITE = -2, "an entry of x is NaN or infinite: u = 0"
    UNCERTIFIED = -3, "active-set search: no answer passed the KKT check: u is the fallback"

    def __new__(cls, value: int, doc: str) -> FirmwareStatus:
        member = int.__new__(cls, value)
        member._value_ = value
        member.doc = doc
        return member


def c_enum(prefix: str) -> list[tuple[str, int, str]]:
    """``(C name, value, description)`` of every status, for the header and cffi."""
    return [(f"{prefix.upper()}_{s.name}", int(s), s.doc) for s in FirmwareStatus]
