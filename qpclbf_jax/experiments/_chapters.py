"""Imports every chapter module so that their registrations take effect."""

from . import _ch2 as _ch2, _run as _run  # noqa: F401
