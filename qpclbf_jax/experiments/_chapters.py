"""Imports every chapter module so that their registrations take effect."""

from . import (  # noqa: F401  (imported for their registrations)
    _ch2 as _ch2,
    _ch3 as _ch3,
    _ch4 as _ch4,
    _ch5 as _ch5,
    _run as _run,
)
