"""Planning with latent world models (CompACT Sec. H, NWM): CEM, plan parametrisations, costs.

* `cem`: pure functional Cross-Entropy Method (`make_params`, `init`, `ask`, `tell`, `plan`,
  `minimize`, `warm_start`).
* `parametrize`: `StraightLine` (NWM's (u_x, u_y, phi) endpoint) and `FreeSequence` [H, A];
  `integrate_actions` (nav kinematics).
* `costs`: `latent_cost` (Eq. 3), `pixel_cost`, `lpips_cost`, `energy` and its terms,
  `mean_over_rollouts`.

See docs/planning.md. (The `Agent`, which bundles tokenizer, world model, cost and planner,
lives in `agent.py` and is exported here once it exists.)
"""

from wmplan.planning import cem, costs, parametrize
from wmplan.planning.cem import CEMParams, CEMState
from wmplan.planning.costs import energy, latent_cost, mean_over_rollouts, pixel_cost
from wmplan.planning.parametrize import (
    PARAMETRIZATIONS,
    FreeSequence,
    Parametrization,
    StraightLine,
    integrate_actions,
)

__all__ = [
    "PARAMETRIZATIONS",
    "CEMParams",
    "CEMState",
    "FreeSequence",
    "Parametrization",
    "StraightLine",
    "cem",
    "costs",
    "energy",
    "integrate_actions",
    "latent_cost",
    "mean_over_rollouts",
    "parametrize",
    "pixel_cost",
]
