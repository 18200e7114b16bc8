"""Per-case status codes of the closed loop (like diffrax's `RESULTS`)."""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """A case's status code (`SimulationResult.status`, a dataset's ``status``), like
    diffrax's `RESULTS`: 0 for a case that ran to the end, else why it was frozen. The plant's
    own checks (`AbstractPlant.failure`) give `NAN` (a non-finite state) and `TILT_LIMIT`
    (the quadrotor's roll or pitch beyond its `tilt_limit`); the loop adds `SINGULAR` (the
    controller could not compute its input) and `DIVERGED` (a position error beyond
    `ClosedLoop.divergence_bound`). The values are what datasets store."""

    OK = 0
    DIVERGED = 1
    SINGULAR = 2
    TILT_LIMIT = 3
    NAN = 4


STATUS_NAMES = tuple(s.name.lower() for s in Status)
"""The names of the codes, by value: ("ok", "diverged", "singular", "tilt_limit", "nan")."""
