"""Study 'robustness': `python studies/robustness.py --out DIR [--log PATH] [--quick] [--json PATH]`.

Cases (a)-(d) x {impedance at r_d, impedance at 2 r_d, normal-force at r_d}, and the parameter
analysis (JSON key ``parameter_analysis``, figure ``robustness-parameters.png``): contact stiffness
(presets' damping ratio kept; rigid contact), friction mu and the uncertainty scale, one at a time,
through the campaign machinery (resumable in ``DIR/parameter-analysis``). ``--quick``: 12 short
analysis runs (cases d and a); the full analysis is 123 runs of 14 s (about 15-20 min on 2 cores).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from symslide.studies import script_main  # noqa: E402

__all__ = []

if __name__ == "__main__":
    sys.exit(script_main("robustness"))
