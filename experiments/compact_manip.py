"""The CompACT manipulation experiment (Tab. 3 IDM, Tab. 2 hierarchical closed loop, Fig. 10
video prediction) on the MJX push / manipulator task: see `wmplan.experiments.compact_manip`.

python experiments/compact_manip.py --task push --preset small --out runs/compact_manip  # GPU
python experiments/compact_manip.py --task push --preset tiny --image-size 16 --episodes 6 \\
    --heldout-episodes 3 --steps-per-episode 8 --target-steps 4 --tok-steps 4 --wm-steps 4 \\
    --idm-steps 4 --tokens 8 --closed-loop-episodes 2 --closed-loop-steps 2 --population 8 \\
    --elites 2 --iterations 1 --idm-sample-steps 4 --video-windows 4 --batch-size 4 \\
    --fast-compile --out runs/manip_tiny                                    # CPU smoke run
python experiments/compact_manip.py --help                                  # every flag
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from wmplan.experiments.compact_manip import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
