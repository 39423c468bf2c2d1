"""Study 'discrepancy': `python studies/discrepancy.py --out DIR [--log PATH] [--quick] [--json PATH]`."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from symslide.studies import script_main  # noqa: E402

__all__ = []

if __name__ == "__main__":
    sys.exit(script_main("discrepancy"))
