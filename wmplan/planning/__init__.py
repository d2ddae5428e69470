"""Planning with latent world models (CompACT Sec. H, NWM): CEM, plan parametrisations, costs.

* `cem`: pure functional Cross-Entropy Method (`make_params`, `init`, `ask`, `tell`, `plan`,
  `minimize`, `warm_start`).
* `parametrize`: `StraightLine` (NWM's (u_x, u_y, phi) endpoint) and `FreeSequence` [H, A];
  `integrate_actions` (nav kinematics).
* `costs`: `latent_cost` (Eq. 3), `pixel_cost`, `lpips_cost`, `energy` and its terms,
  `mean_over_rollouts`.

* `agent`: `Agent` (tokenizer + world model + cost + CEM behind one jitted `act`),
  `AgentConfig`, `AgentState`.
* `mpc`: `closed_loop` / `make_closed_loop`, E episodes x T steps of (act, env.step) in one
  jitted scan.

See docs/planning.md.
"""

from wmplan.planning import agent, cem, costs, mpc, parametrize
from wmplan.planning.agent import Agent, AgentConfig, AgentState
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
    "Agent",
    "AgentConfig",
    "AgentState",
    "CEMParams",
    "CEMState",
    "FreeSequence",
    "Parametrization",
    "StraightLine",
    "agent",
    "cem",
    "costs",
    "energy",
    "integrate_actions",
    "latent_cost",
    "mean_over_rollouts",
    "mpc",
    "parametrize",
    "pixel_cost",
]
