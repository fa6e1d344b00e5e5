"""``gesturestream train``: the parser needs no torch; running it does (the ``train`` extra)."""

from __future__ import annotations

import argparse

from gesturestream.training.config import add_arguments

__all__ = ["add_arguments", "run"]


def run(args: argparse.Namespace) -> int:
    from gesturestream.training.train import main

    return main(args)
