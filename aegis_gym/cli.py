"""The ``aegis-gym`` command line.

- ``aegis-gym report RUN_DIR... [--out DIR]``: merge run directories into one table (see
  :mod:`aegis_gym.pipeline.report`).

Experiments themselves run through Hydra: ``python run.py [overrides]`` (see docs/pipeline.md).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

COMMANDS = {"report": "merge run directories into one CAR/TSR/ETS table"}


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch ``aegis-gym COMMAND ...``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: aegis-gym COMMAND [ARGS]\n\ncommands:")
        for name, text in COMMANDS.items():
            print(f"  {name:<8} {text}")
        print("\nexperiments: python run.py --help")
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command == "report":
        from aegis_gym.pipeline.report import main as report_main

        return report_main(rest)
    print(f"aegis-gym: unknown command {command!r}; valid commands: {', '.join(COMMANDS)}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
