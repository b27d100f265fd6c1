"""Command line: ``torchsph simulate``, ``bench``, ``generate``, ``info`` and ``build-ext``, one module each."""

from __future__ import annotations

import argparse
import sys

from . import bench, build_ext, generate, info, simulate

COMMANDS = (simulate, bench, generate, info, build_ext)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchsph", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
