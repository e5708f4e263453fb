"""Command line entry point `tracktune`."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("tracktune: the dashboard is not built yet", file=sys.stderr)
    return 0
