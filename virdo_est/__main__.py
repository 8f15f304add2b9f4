"""``python -m virdo_est`` runs the ``virdo-est`` console script.

virdo_est is the lowest layer and imports neither ``replay`` nor ``calibration``; the command line lives in
``replay.cli``, so this looks the entry point up through the installed distribution's metadata.
"""

from __future__ import annotations

import sys
from importlib.metadata import entry_points


def _main() -> int:
    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "virdo-est"]
    result = ep.load()()
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(_main())
