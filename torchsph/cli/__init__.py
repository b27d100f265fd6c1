"""Command line: ``torchsph simulate``, ``bench``, ``generate``, ``train`` / ``rollout``, ``info`` and
``build-ext``, one module each."""

from __future__ import annotations

import argparse
import sys

import torch

from . import bench, build_ext, generate, info, simulate, train

COMMANDS = (simulate, bench, generate, train, info, build_ext)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchsph", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    return parser


def main(argv=None) -> int:
    """Run one command; returns its exit code (2 with a one-line error for bad input).

    Called in-process (tests, notebooks), it leaves torch's thread count as it found it.
    """
    args = build_parser().parse_args(argv)
    threads = torch.get_num_threads()
    try:
        return args.fn(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


if __name__ == "__main__":
    sys.exit(main())
