"""The `cosim` command. Thin: it parses arguments, loads a scenario and calls the runner."""

from __future__ import annotations

import argparse
import sys

from cosim import __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cosim",
        description="Fly a team of JSBSim UAVs with a switching-time leader-selection advisor.",
    )
    parser.add_argument("--version", action="version", version=f"cosim {__version__}")
    parser.add_subparsers(dest="command", metavar="COMMAND")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    return 0
