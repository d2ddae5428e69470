"""The CompACT navigation experiment (Tab. 4) end to end: see `wmplan.experiments.compact_nav`.

python experiments/compact_nav.py --preset small --out runs/compact_nav       # one GPU
python experiments/compact_nav.py --preset quickstart --out runs/cn_quick      # CPU minutes
python experiments/compact_nav.py --help                                       # every flag
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from wmplan.experiments.compact_nav import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
