"""NWM-protocol planning evaluation: relative poses, the report, ATE/RPE against a hand
computation, and the pictures — on the session's tiny nav world model."""

from __future__ import annotations

import json
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from PIL import Image

from tests.data.test_tokens import tiny_world
from tests.train.test_world_model_training import trained_run
from wmplan.data.format import Dataset
from wmplan.eval.metrics import ate, rpe
from wmplan.eval.planning import (
    _pairs,
    _ranks,
    cost_rank_correlation,
    evaluate_planning,
    oracle_trajectories,
    relative_poses,
)
from wmplan.planning.agent import Agent, AgentConfig
from wmplan.planning.parametrize import StraightLine


def test_relative_poses_puts_the_start_at_the_origin_facing_x():
    # start at (1, 2) facing +y; then 1 m ahead (to (1, 3)) and 1 m to its right (to (2, 3))
    poses = np.array([[1.0, 2.0, np.pi / 2], [1.0, 3.0, np.pi / 2], [2.0, 3.0, np.pi]])
    rel = relative_poses(poses)
    np.testing.assert_allclose(rel[0], [0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(rel[1], [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(rel[2], [1.0, -1.0, np.pi / 2], atol=1e-6)


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    world = tiny_world(tmp_path_factory)
    run = trained_run(tmp_path_factory, "nav")
    out = tmp_path_factory.mktemp("plan")
    config = AgentConfig(horizon=4, population=6, elites=2, rollouts=2)
    report = evaluate_planning(
        str(run), world.heldout, str(out), config=config, pairs=8, latency_repeats=2
    )
    tau = Agent.from_run(str(run), config).world_model.context
    truth = relative_poses(_pairs(Dataset(world.heldout), tau, 4, 8, 0)["pose"][:, tau - 1 :])
    return report, out, truth


def test_report_is_consistent_and_written(planned):
    report, out, truth = planned
    on_disk = json.loads((out / "planning.json").read_text())
    assert on_disk == report
    n = report["pairs"]
    assert n >= 1 and len(report["ate_per_pair"]) == len(report["rpe_per_pair"]) == n
    assert report["ate"] == pytest.approx(np.mean(report["ate_per_pair"]))
    assert all(np.isfinite(x) and x >= 0 for x in report["ate_per_pair"] + report["rpe_per_pair"])
    lat = report["plan_latency"]
    assert lat["median_s"] > 0 and lat["repeats"] == 2 and lat["compile_s"] > 0
    # the compiled act's arguments are the agent's parameters that the act uses (the latent
    # cost never reads the tokenizer's decoder: XLA drops it), the state, the frame and a key
    agent = Agent.from_run(report["run"], AgentConfig(horizon=4, population=6, elites=2,
                                                      rollouts=2))  # fmt: skip
    param_bytes = sum(x.nbytes for x in jax.tree.leaves(agent.params))
    mem = lat["memory"]
    assert 0.1 * param_bytes < mem["argument"] < param_bytes + 2**20
    assert mem["total"] == mem["temp"] + mem["argument"] + mem["output"] - mem["alias"]
    assert report["config"]["horizon"] == 4 and report["config"]["population"] == 6
    assert report["closed_loop"] is None
    # the stand-still reference: the RMS distance of the same pairs' true poses from the start
    assert len(truth) == n
    still = np.sqrt(np.mean(np.sum(truth[..., :2] ** 2, -1), -1))
    assert report["ate_stand_still"] == pytest.approx(float(np.mean(still)), rel=1e-5)
    steps = np.sqrt(np.mean(np.sum(np.diff(truth[..., :2], axis=-2) ** 2, -1), -1))
    assert report["rpe_stand_still"] == pytest.approx(float(np.mean(steps)), rel=1e-5)
    # the oracle reference: finite, and its own per-pair errors average to it
    assert np.isfinite(report["ate_oracle"]) and report["ate_oracle"] >= 0
    assert np.isfinite(report["rpe_oracle"]) and report["rpe_oracle"] >= 0
    corr = [x for x in report["cost_rank_correlation_per_pair"] if x is not None]
    assert len(report["cost_rank_correlation_per_pair"]) == n and corr
    assert all(-1 - 1e-6 <= x <= 1 + 1e-6 for x in corr)
    assert report["cost_rank_correlation"] == pytest.approx(np.mean(corr))
    for name in ("trajectories.png", "candidates.png"):
        assert Image.open(out / name).size[0] > 0


def test_oracle_plan_reaches_a_goal_the_straight_line_can_reach(tmp_path_factory):
    run = trained_run(tmp_path_factory, "nav")
    h = 4
    agent = Agent.from_run(
        str(run), AgentConfig(horizon=h, population=64, elites=8, iterations=4, rollouts=1)
    )
    # two true paths that are straight lines without turning, inside the plan's bounds
    # (|u_x| <= 4 x 0.3 m, |u_y| <= 4 x 0.15 m): the parametrisation can follow them exactly
    goals = np.array([[0.8, 0.3], [-0.5, -0.4]], np.float32)
    frac = np.arange(h + 1, dtype=np.float32)[:, None] / h
    truth = np.concatenate([goals[:, None] * frac, np.zeros((2, h + 1, 1), np.float32)], -1)
    oracle = oracle_trajectories(agent, truth)
    assert oracle.shape == truth.shape
    np.testing.assert_allclose(oracle[:, 0], 0.0)  # every plan starts at the start pose
    reached = np.linalg.norm(oracle[:, -1, :2] - goals, axis=-1)
    assert np.all(reached < 0.1), reached  # vs 0.85 / 0.64 m for standing still
    assert float(np.max(ate(oracle, truth))) < 0.1
    with pytest.raises(ValueError, match="truth must be"):
        oracle_trajectories(agent, truth[:, :-1])


def test_metrics_follow_evo_definitions():
    # a planned path that overshoots a straight 1 m/step truth by 10 % every step
    truth = np.stack([np.arange(5.0), np.zeros(5), np.zeros(5)], -1)[None]
    pred = truth * np.array([1.1, 1.0, 1.0])
    errors = 0.1 * np.arange(5.0)
    assert float(ate(pred, truth)[0]) == pytest.approx(np.sqrt(np.mean(errors**2)), rel=1e-5)
    assert float(rpe(pred, truth)[0]) == pytest.approx(0.1, rel=1e-5)


def test_ranks_share_ties():
    np.testing.assert_allclose(_ranks(np.array([3.0, 1.0, 3.0, 2.0])), [2.5, 0.0, 2.5, 1.0])


def test_cost_rank_correlation_scores_how_costs_order_candidates():
    agent = SimpleNamespace(parametrization=StraightLine(horizon=4))
    rng = np.random.default_rng(0)
    candidates = rng.uniform(-1, 1, (3, 10, 3)).astype(np.float32)  # (u_x, u_y, phi)
    truth = np.zeros((3, 5, 3), np.float32)
    truth[:, -1, :2] = [0.5, 0.2]  # the true goal position
    dist = np.linalg.norm(candidates[..., :2] - truth[:, None, -1, :2], axis=-1)  # [3, 10]
    costs = np.stack([dist[0] ** 2, -dist[1], np.full(10, np.inf)])  # right, reversed, none
    costs[2, :2] = [1.0, 2.0]  # two finite costs: too few to rank
    corr = cost_rank_correlation(agent, candidates, costs, truth)
    np.testing.assert_allclose(corr[:2], [1.0, -1.0], atol=1e-6)
    assert np.isnan(corr[2])
    with pytest.raises(ValueError, match="must share B"):
        cost_rank_correlation(agent, candidates, costs[:2], truth)
