"""GNS training program: ``python train/gns.py train CONFIG [--set section.key=value ...]``.

Also ``python train/gns.py rollout RUN_OR_CHECKPOINT [--split test]`` and, data-parallel,
``torchrun --nproc_per_node 2 train/gns.py train CONFIG``. See train/README.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script from a checkout: import this checkout's torchsph
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from torchsph.cli.train import main as _main


def main(argv=None) -> int:
    """Run the ``train`` / ``rollout`` command line (``argv``: arguments without the program name)."""
    return _main(argv)


if __name__ == "__main__":
    sys.exit(main())
