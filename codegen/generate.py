"""Generator entry point: ``python codegen/generate.py [DIR]`` writes the C controller, then runs ``make all check``.

DIR defaults to codegen/generated.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # run from a checkout without installing

from symslide.codegen import generator  # noqa: E402

__all__ = ["main"]


def main(argv=None) -> int:
    """Write the generated controller and build and test it; return make's exit status."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("out", nargs="?", default=str(HERE / "generated"),
                        help="output folder (default codegen/generated)")
    parser.add_argument("--wheels", type=int, nargs="+", default=list(generator.SUPPORTED_WHEELS))
    parser.add_argument("--no-build", action="store_true", help="only write the sources")
    args = parser.parse_args(argv)
    for path in generator.write(args.out, args.wheels):
        print(path)
    if args.no_build:
        return 0
    proc = subprocess.run(["make", "-C", args.out, "all", "check"])
    subprocess.run(["make", "-C", args.out, "clean"], capture_output=True)
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
