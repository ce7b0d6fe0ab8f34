"""The one base of user-facing errors: what the CLI reports in one line with exit 2.

Anything else that escapes is a bug and keeps its traceback.
"""
from __future__ import annotations


class FleetBridgeError(Exception):
    """Bad input, a refused or unreachable vehicle, an unreadable file: the message says which and why."""


class InputError(FleetBridgeError, ValueError):
    """A command-line value or argument that cannot be used; the message names the flag."""
