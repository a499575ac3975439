"""The ``aegis-gym`` command line.

- ``aegis-gym report RUN_DIR... [--out DIR] [--no-plots]``: merge run directories into one
  CAR/TSR/ETS table (see :mod:`aegis_gym.pipeline.report`).
- ``aegis-gym download [--dest DIR] [--url URL] [--force]``: fetch the SafeLIBERO data pack
  (see :func:`aegis_gym.envs.datapack.download`).

Experiments themselves run through Hydra: ``python run.py [overrides]`` (see docs/pipeline.md).
"""

from __future__ import annotations

import argparse
import sys
import zipfile
from collections.abc import Sequence

COMMANDS = {
    "report": "merge run directories into one CAR/TSR/ETS table",
    "download": "fetch the SafeLIBERO data pack",
}


def download_main(argv: Sequence[str]) -> int:
    """The ``download`` command; returns the exit status."""
    from aegis_gym.envs import datapack

    parser = argparse.ArgumentParser(prog="aegis-gym download", description="Fetch the SafeLIBERO data pack.")
    parser.add_argument("--dest", default=None, help=f"target folder (default: {datapack.default_data_dir()})")
    parser.add_argument("--url", default=datapack.RELEASE_URL, help="release archive (zip; file:// URLs work)")
    parser.add_argument("--force", action="store_true", help="overwrite a non-empty target folder")
    args = parser.parse_args(argv)
    try:
        datapack.download(args.dest, args.url, force=args.force)
    except (OSError, zipfile.BadZipFile) as error:  # DataPackError and FileExistsError are OSErrors
        parser.exit(1, f"aegis-gym download: {error}\n")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch ``aegis-gym COMMAND ...``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: aegis-gym COMMAND [ARGS]\n\ncommands:")
        for name, text in COMMANDS.items():
            print(f"  {name:<9} {text}")
        print("\nexperiments: python run.py --help")
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command == "report":
        from aegis_gym.pipeline.report import main as report_main

        return report_main(rest)
    if command == "download":
        return download_main(rest)
    print(f"aegis-gym: unknown command {command!r}; valid commands: {', '.join(COMMANDS)}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
