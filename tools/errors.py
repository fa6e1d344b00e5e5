"""The error a command raises for a user's mistake or a missing piece: tools/cli.py
prints its one line, with no traceback, and exits 2 (as argparse does for a
mistake in the options)."""

from __future__ import annotations


class CommandError(Exception):
    """A user's mistake or a missing piece: one line for the user, no traceback."""
