"""Imports every chapter module so that their registrations take effect."""

from . import _ch2 as _ch2, _run as _run  # noqa: F401
from . import _ch3 as _ch3  # noqa: F401
from . import _ch5 as _ch5  # noqa: F401
from . import _ch4 as _ch4  # noqa: F401
