"""What the planning agent is configured by: `AgentConfig` (the paper's navigation planner by
default), `manipulation_config` (CEM over free action sequences within an env's bounds) and
`run_config` (the default planner of a trained world-model run). `planning.agent` re-exports
all three.
"""

from __future__ import annotations

import dataclasses
import json
import numbers
import pathlib
from typing import Any

from wmplan.data.metadata import read_metadata
from wmplan.planning.parametrize import NAV_MAX_STEP, FreeSequence, StraightLine

PARAMETRIZATION_NAMES = ("free", "straight_line")
COSTS = ("latent", "pixel")


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Planner settings (defaults: CompACT Sec. H / NWM: N = 80, K = 5, I = 1, M = 3, H = 8).

    Shape-defining sizes are static (a change recompiles). The history length is not a field:
    it is the world model's ``context`` (tau).

    Attributes:
      parametrization: "straight_line" (NWM: decision (u_x, u_y, phi)) or "free" (a
        clipped action sequence [H, A]).
      horizon: H planned steps.
      population, elites, iterations, rollouts: CEM's N, K, I and M.
      cost: "latent" (Eq. 3 on FSQ codes, no decoding) or "pixel" (decode, then
        `costs.pixel_cost`).
      latent_ord: 1 (Eq. 3) or 2 (Euclidean per token, CompACT's code).
      pixel_metric: "mse" or "ssim" (1 - SSIM).
      final_only: True (paper): the distance of the last predicted frame; False: the mean
        over the H frames.
      warm_start: keep the executed plan, shifted by one step, as the next CEM mean (MPC);
        False: every step starts from the parametrisation's default mean.
      execute: "best" (Alg. 1 l. 26: the last iteration's cheapest candidate) or "mean"
        (the refit mean, what NWM's code executes).
      max_step: per-step action bounds |a_i| <= max_step[i] (nav: (0.3 m, 0.15 m, 0.6 rad));
        its length is the action size A (3 for "straight_line").
      std_fraction: initial CEM std as a fraction of the decision bounds.
      momentum: CEM smoothing of mean/std across iterations (0 = Alg. 1).
      decode_steps: MaskGIT steps of a compact tokenizer's decoder for the pixel cost
        (static; None = the tokenizer's default; target tokenizers take none).
    """

    parametrization: str = "straight_line"
    horizon: int = 8
    population: int = 80
    elites: int = 5
    iterations: int = 1
    rollouts: int = 3
    cost: str = "latent"
    latent_ord: int = 1
    pixel_metric: str = "mse"
    final_only: bool = True
    warm_start: bool = True
    execute: str = "best"
    max_step: tuple[float, ...] = NAV_MAX_STEP
    std_fraction: float = 0.5
    momentum: float = 0.0
    decode_steps: int | None = None

    def __post_init__(self):
        def need(ok: bool, name: str, what: str):
            if not ok:
                raise ValueError(f"AgentConfig.{name} must be {what}; got {getattr(self, name)!r}")

        need(
            self.parametrization in PARAMETRIZATION_NAMES,
            "parametrization",
            "'free' or 'straight_line'",
        )
        need(self.cost in COSTS, "cost", "'latent' or 'pixel'")
        need(self.latent_ord in (1, 2), "latent_ord", "1 or 2")
        need(self.pixel_metric in ("mse", "ssim"), "pixel_metric", "'mse' or 'ssim'")
        need(self.execute in ("best", "mean"), "execute", "'best' or 'mean'")
        for name in ("horizon", "population", "elites", "iterations", "rollouts"):
            value = getattr(self, name)
            ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
            need(ok and value >= 1, name, "an int >= 1")
        need(self.elites <= self.population, "elites", f"<= population ({self.population})")
        object.__setattr__(self, "max_step", tuple(float(m) for m in self.max_step))
        ok = len(self.max_step) >= 1 and all(m > 0 for m in self.max_step)
        need(ok, "max_step", "a non-empty tuple of positive bounds")
        if self.parametrization == "straight_line":
            what = "three bounds (dx, dy, dyaw) for parametrization 'straight_line'"
            need(len(self.max_step) == 3, "max_step", what)
        need(float(self.std_fraction) > 0, "std_fraction", "> 0")
        need(0.0 <= float(self.momentum) < 1.0, "momentum", "in [0, 1)")
        steps = self.decode_steps
        ok = steps is None or (
            isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1
        )
        need(ok, "decode_steps", "None or an int >= 1")

    def make_parametrization(self) -> StraightLine | FreeSequence:
        """The `parametrize` object these settings describe."""
        if self.parametrization == "straight_line":
            return StraightLine(
                horizon=self.horizon, max_step=self.max_step, std_fraction=self.std_fraction
            )
        return FreeSequence(
            horizon=self.horizon,
            low=tuple(-m for m in self.max_step),
            high=self.max_step,
            std_fraction=self.std_fraction,
        )


def manipulation_config(
    action_high: tuple[float, ...], world_model: Any, **overrides: Any
) -> AgentConfig:
    """The manipulation planner: CEM over free action sequences within |a_i| <= action_high[i],
    H = min(8, the world model's trained horizon), N 64, K 6, I 2, M 1, latent cost;
    `overrides` replace fields."""
    fields = dict(
        parametrization="free",
        horizon=min(8, int(getattr(world_model, "horizon", 8))),
        population=64,
        elites=6,
        iterations=2,
        rollouts=1,
        max_step=tuple(float(v) for v in action_high),
    )
    return AgentConfig(**{**fields, **overrides})


def run_config(wm_run_dir: str, world_model: Any) -> AgentConfig:
    """The default planner for a trained world-model run: the paper's (`AgentConfig()`) for a
    nav model, `manipulation_config` within the training data's action bounds (read from
    the dataset the run names) for any other kind.

    Raises:
      ValueError naming `config` when a manip run's dataset (its bounds) cannot be read.
    """
    run = json.loads((pathlib.Path(wm_run_dir) / "config.json").read_text())
    if run["world_model"]["kind"] == "nav":
        return AgentConfig()
    data = run["data"]["path"]
    try:
        high = read_metadata(data)["action_high"]
    except (FileNotFoundError, ValueError) as e:
        raise ValueError(
            f"config: {wm_run_dir} is a {run['world_model']['kind']} world model; its action "
            f"bounds come from its dataset {data}, which cannot be read ({e}); pass an "
            "AgentConfig (e.g. planning.agent.manipulation_config(env.action_high, wm))"
        ) from e
    return manipulation_config(tuple(high), world_model)
