"""The CompACT navigation experiment (CompACT Tab. 4) on the MJX nav task, from an empty folder.

Stages (each resumes: finished collection shards are kept, training continues from the
latest checkpoint, evaluations are cached in ``<out>/stages/`` by the settings, so a rerun
after an interruption or a deadline picks up where it stopped):

  1. collect nav episodes on training layouts, and held-out-layout episodes for evaluation;
  2. train the target tokenizer, then CompACT tokenizers at each of ``tokens``;
  3. evaluate the tokenizers on held-out layouts (PSNR, SSIM, token accuracy, a grid);
  4. train a nav world model (CDiT) on the tokens of each tokenizer;
  5. evaluate the world models on held-out layouts (token accuracy, rollout PSNR, strips);
  6. plan with each world model (CEM, NWM protocol: start and goal frames H = 8 steps apart
     on held-out trajectories; ATE / RPE of the planned trajectory, plan latency);
  7. closed-loop goal reaching in MJX on held-out layouts with each (success rate, steps),
     after every world model's open-loop row (it is the longest stage).

``--skip tokenizer_eval wm_eval`` leaves out stages 3 and 5 (a run for the table alone).

Results land in ``<out>/eval/`` (tokenizer_eval.json, reconstructions.png),
``<out>/wm_eval/`` (world_model_eval.json, rollouts.png) and ``<out>/plan_<tokenizer>/``
(planning.json, trajectories.png, candidates.png); the summary table is ``<out>/table.md``
(and ``planning_summary.json``, and ``ate_latency.png``: ATE against plan latency with the
act's memory as the bubble, CompACT Fig. 8), rewritten after each planning and each
closed-loop row.

Settings come in presets (`PRESETS`): ``quickstart`` (tiny models, a CPU finishes in
minutes; what ``wmplan quickstart`` runs without a GPU), ``small`` (one GPU, ~20 minutes)
and ``paper`` (the paper-size models). Any field can be overridden:

    python experiments/compact_nav.py --preset small --out runs/compact_nav
    python experiments/compact_nav.py --preset quickstart --wm-steps 500 --out runs/cn

Unmasking steps: the world model samples a frame in N // 2 steps by default (the paper's 8
for 16 tokens and 4 for 8); ``max_wm_decode_steps`` caps that for many-token baselines
(256 target tokens would take 128 steps a frame), so the baseline plans at a cost a user
would accept. The cap is stored in the world-model run's config.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time
from collections.abc import Callable
from typing import Any

from wmplan.config import parse_key_values
from wmplan.experiments.stages import cached


@dataclasses.dataclass(frozen=True)
class NavExperiment:
    """Settings of the pipeline (module docstring); sizes are per stage.

    Attributes:
      preset: tokenizer (and default world-model) preset: "tiny" | "small" | "paper".
      wm_preset: world-model preset (None: ``preset``).
      episodes, steps_per_episode, heldout_episodes: nav data (train and held-out layouts).
      target_steps, tok_steps, wm_steps: training steps of the target tokenizer, each CompACT
        tokenizer and each world model.
      tokens: CompACT token counts to train.
      wm_on: tokenizer names ("target", "compact16", ...) to train world models on (None:
        all trained tokenizers).
      wm_overrides: world-model config overrides ((field, value), ...), e.g.
        (("head", "factorized"),) for the per-FSQ-channel head.
      compact_overrides: CompACT tokenizer config overrides, e.g. (("features", "target"),)
        for a resampler over the target tokenizer's codes instead of a ViT.
      batch_size, lr, seed: shared training settings.
      max_wm_decode_steps: cap on a world model's unmasking steps per frame (None: no cap).
      pairs: start/goal pairs of the NWM protocol.
      population, rollouts: CEM's N and M (paper: 80 and 3; K = 5, I = 1, H = 8).
      closed_loop_episodes, closed_loop_steps: MJX goal-reaching episodes (0: skip) and
        their length.
      closed_loop_on: tokenizer names to run closed loop for (None: all).
      tokenizer_eval_frames: held-out frames for the tokenizer evaluation.
      latency_repeats: timed `act` calls for the plan latency (median reported).
      skip: evaluation stages not to run: "tokenizer_eval", "wm_eval" (a short run that
        only needs the planning table, or one whose evaluations an earlier run recorded).
      deadline: seconds of wall time after which no new stage starts (None: no limit).
    """

    preset: str = "small"
    wm_preset: str | None = None
    episodes: int = 1024
    steps_per_episode: int = 32
    heldout_episodes: int = 64
    target_steps: int = 2000
    tok_steps: int = 2000
    wm_steps: int = 4000
    tokens: tuple[int, ...] = (16, 8)
    wm_on: tuple[str, ...] | None = None
    wm_overrides: tuple = ()
    compact_overrides: tuple = ()
    batch_size: int = 64
    lr: float = 3e-4
    seed: int = 0
    max_wm_decode_steps: int | None = 16
    pairs: int = 64
    population: int = 80
    rollouts: int = 3
    closed_loop_episodes: int = 64
    closed_loop_steps: int = 32
    closed_loop_on: tuple[str, ...] | None = None
    tokenizer_eval_frames: int = 256
    latency_repeats: int = 20
    skip: tuple[str, ...] = ()
    deadline: float | None = None

    @property
    def tokenizer_names(self) -> tuple[str, ...]:
        """The tokenizers trained: "target" and "compact<N>" for each N of `tokens`."""
        return ("target", *(f"compact{n}" for n in self.tokens))

    def validate(self) -> None:
        if self.preset not in ("tiny", "small", "paper"):
            raise ValueError(f"preset must be 'tiny', 'small' or 'paper'; got {self.preset!r}")
        if self.wm_preset not in (None, "tiny", "small", "paper"):
            raise ValueError(f"wm_preset must be None, 'tiny', 'small' or 'paper'; got "
                             f"{self.wm_preset!r}")  # fmt: skip
        positive = (
            "episodes", "steps_per_episode", "heldout_episodes", "target_steps", "tok_steps",
            "wm_steps", "batch_size", "pairs", "population", "rollouts", "closed_loop_steps",
            "tokenizer_eval_frames", "latency_repeats",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1; got {value!r}")
        if not isinstance(self.closed_loop_episodes, int) or self.closed_loop_episodes < 0:
            raise ValueError(
                f"closed_loop_episodes must be an int >= 0; got {self.closed_loop_episodes!r}"
            )
        if not self.tokens or any(not isinstance(n, int) or n < 1 for n in self.tokens):
            raise ValueError(f"tokens must be positive ints; got {self.tokens!r}")
        if self.max_wm_decode_steps is not None and self.max_wm_decode_steps < 1:
            raise ValueError(f"max_wm_decode_steps must be None or >= 1; got "
                             f"{self.max_wm_decode_steps!r}")  # fmt: skip
        # wm_on / closed_loop_on filter the trained tokenizers (presets list more names than
        # a given --tokens trains); one that selects none of them asks for nothing.
        names = self.tokenizer_names
        for field in ("wm_on", "closed_loop_on"):
            chosen = getattr(self, field)
            if chosen and not set(chosen) & set(names):
                raise ValueError(f"{field} selects none of the tokenizers this experiment "
                                 f"trains {names}; got {tuple(chosen)}")  # fmt: skip
        unknown = set(self.skip) - set(SKIPPABLE)
        if unknown:
            raise ValueError(f"skip takes stages from {SKIPPABLE}; got {sorted(unknown)}")
        if self.steps_per_episode < 13:
            raise ValueError(
                f"steps_per_episode must be >= 13 (4 history frames + 8 planned steps + 1); "
                f"got {self.steps_per_episode}"
            )


SKIPPABLE = ("tokenizer_eval", "wm_eval")

PRESETS: dict[str, NavExperiment] = {
    # CPU minutes (2 cores): tiny models, few steps; shows the pipeline, not the paper's
    # numbers. The factorised head: a 64,000-way softmax costs ~50x more per plan on a CPU.
    "quickstart": NavExperiment(
        preset="tiny",
        episodes=64,
        steps_per_episode=24,
        heldout_episodes=16,
        target_steps=200,
        tok_steps=200,
        wm_steps=300,
        tokens=(16, 8),
        wm_overrides=(("head", "factorized"),),
        batch_size=32,
        lr=1e-3,
        max_wm_decode_steps=8,
        pairs=8,
        population=32,
        rollouts=2,
        closed_loop_episodes=8,
        closed_loop_steps=12,
        # The cheapest row only: each closed loop is a ~70-85-s compile on 2 cores, and the
        # quickstart must stay within 15 minutes on slow days (14 min 52 s with two, 12-24).
        closed_loop_on=("compact8",),
        tokenizer_eval_frames=64,
        latency_repeats=5,
    ),  # fmt: skip
    "small": NavExperiment(),
    "paper": NavExperiment(preset="paper", wm_steps=20_000, batch_size=128, lr=1e-4),
}


def _write_table(out: pathlib.Path, rows: list[dict], cfg: NavExperiment) -> None:
    """Writes <out>/table.md, <out>/planning_summary.json (each atomically, through a
    temporary file) and <out>/ate_latency.png (CompACT Fig. 8) for `rows`."""
    from wmplan.eval.planning import plot_ate_latency

    table = format_table(rows)
    planner = f"CEM N {cfg.population}, K 5, I 1, M {cfg.rollouts}, H 8, latent cost"
    device = rows[0]["device"]
    text = f"{table}\n\ndevice: {device}; planner: {planner}; {cfg.pairs} held-out pairs\n"
    for path, content in ((out / "table.md", text),
                          (out / "planning_summary.json", json.dumps(rows, indent=1))):  # fmt: skip
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(content)
        tmp.replace(path)
    plot_ate_latency(rows, out / "ate_latency.png")


def world_model_overrides(config: NavExperiment, num_tokens: int) -> tuple:
    """The world-model overrides for `num_tokens`-token frames: ``config.wm_overrides`` plus
    ``decode_steps = max_wm_decode_steps`` when N // 2 default steps would exceed the cap."""
    overrides = tuple(config.wm_overrides)
    cap = config.max_wm_decode_steps
    if cap is not None and num_tokens // 2 > cap:
        overrides += (("decode_steps", cap),)
    return overrides


def format_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table like CompACT Tab. 4 from `run`'s rows."""
    lines = [
        "| tokenizer | tokens/frame | ATE (m) | RPE (m) | ATE / RPE standing still (m) | "
        "ATE / RPE oracle plan (m) | closed-loop success | steps to success | "
        "plan latency (ms) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        cl = r.get("closed_loop")
        success = f"{cl['success_rate']:.2f} ({cl['episodes']})" if cl else "—"
        steps = cl.get("mean_steps_to_success") if cl else None
        steps = f"{steps:.1f}" if steps is not None else "—"
        still = r.get("ate_stand_still")
        still = f"{still:.3f} / {r['rpe_stand_still']:.3f}" if still is not None else "—"
        oracle = r.get("ate_oracle")
        oracle = f"{oracle:.3f} / {r['rpe_oracle']:.3f}" if oracle is not None else "—"
        lines.append(
            f"| {r['tokenizer']} | {r['num_tokens']} | {r['ate']:.3f} | {r['rpe']:.3f} | "
            f"{still} | {oracle} | {success} | {steps} | "
            f"{r['plan_latency']['median_s'] * 1e3:.1f} |"
        )
    return "\n".join(lines)


def run(
    config: NavExperiment,
    out: str | pathlib.Path,
    *,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Runs (or resumes) the pipeline into `out`.

    Returns:
      {"rows": planning rows (tokenizer, num_tokens, ate, rpe, plan_latency, closed_loop),
      "table": the markdown table (also in <out>/table.md; "" when no planning ran),
      "tokenizers": {name: run dir}, "world_models": {name: run dir}, "seconds"}.
    """
    config.validate()
    from wmplan.data.collect import collect
    from wmplan.eval.planning import evaluate_closed_loop, evaluate_planning
    from wmplan.eval.tokenizer import evaluate_tokenizers
    from wmplan.eval.world_model import evaluate_world_models
    from wmplan.planning.agent import Agent, AgentConfig
    from wmplan.tokenizers import registry
    from wmplan.train.tokenizer import TokenizerRun, train_tokenizer
    from wmplan.train.tokenizer import make_from_config as make_tokenizer_from_config
    from wmplan.train.world_model import WorldModelRun, train_world_model

    cfg = config
    t0 = time.monotonic()
    out = pathlib.Path(out)

    def time_left(stage: str) -> bool:
        if cfg.deadline is None or time.monotonic() - t0 < cfg.deadline:
            log(f"== [{time.monotonic() - t0:6.0f} s] {stage}")
            return True
        log(f"== deadline reached; skipping: {stage}")
        return False

    size = registry.make_tokenizer("target", cfg.preset).image_size
    env = {"image_size": size}
    train_data, eval_data = out / "data" / "nav_train", out / "data" / "nav_heldout"
    time_left(f"collecting nav at {size}x{size}")
    collect(
        "nav", episodes=cfg.episodes, steps=cfg.steps_per_episode, out=str(train_data),
        seed=cfg.seed, episodes_per_shard=min(512, cfg.episodes), env_overrides=env,
        progress=progress,
    )  # fmt: skip
    collect(
        "nav", episodes=cfg.heldout_episodes, steps=cfg.steps_per_episode, out=str(eval_data),
        seed=cfg.seed + 1, episodes_per_shard=cfg.heldout_episodes,
        env_overrides={**env, "layout_split": "heldout"}, progress=progress,
    )  # fmt: skip

    common = dict(
        preset=cfg.preset, batch_size=cfg.batch_size, lr=cfg.lr, seed=cfg.seed, log_every=100,
        ckpt_every=500,
    )  # fmt: skip
    target_dir = out / "target"
    tokenizers: dict[str, pathlib.Path] = {}
    if time_left("training the target tokenizer"):
        run_cfg = TokenizerRun(kind="target", steps=cfg.target_steps, **common)
        train_tokenizer(str(train_data), str(target_dir), run_cfg, progress=progress)
        tokenizers["target"] = target_dir
    for n in cfg.tokens:
        if "target" in tokenizers and time_left(f"training CompACT with {n} tokens"):
            run_dir = out / f"compact{n}"
            run_cfg = TokenizerRun(
                kind="compact", steps=cfg.tok_steps,
                overrides=(*cfg.compact_overrides, ("num_tokens", n)),
                target_run=str(target_dir), **common,
            )  # fmt: skip
            train_tokenizer(str(train_data), str(run_dir), run_cfg, progress=progress)
            tokenizers[f"compact{n}"] = run_dir
    # evaluations are cached by these settings (every field but the deadline and the skipped
    # stages): a rerun skips them; the open-loop planning ignores the closed loop's settings
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("deadline", "skip")}
    plan_settings = {k: v for k, v in settings.items() if not k.startswith("closed_loop")}
    stages = out / "stages"
    skip = set(cfg.skip)
    if (
        tokenizers
        and "tokenizer_eval" not in skip
        and time_left("evaluating tokenizers on held-out layouts")
    ):
        report = cached(
            stages / "tokenizer_eval.json", {**settings, "runs": sorted(tokenizers)},
            lambda: evaluate_tokenizers(
                [str(d) for d in tokenizers.values()], str(eval_data), str(out / "eval"),
                num_frames=cfg.tokenizer_eval_frames,
            ),
        )  # fmt: skip
        for m in report["results"]:
            log(f"   {m['kind']:8s} {m['num_tokens']:4d} tokens: PSNR {m['psnr']:.2f} dB, "
                f"SSIM {m['ssim']:.3f}")  # fmt: skip

    world_models: dict[str, str] = {}
    for name in cfg.wm_on or list(tokenizers):
        if name not in tokenizers:
            continue
        if time_left(f"training the nav world model on {name} tokens"):
            tok_config = json.loads((tokenizers[name] / "config.json").read_text())
            n_tok = int(make_tokenizer_from_config(tok_config).num_tokens)
            overrides = world_model_overrides(cfg, n_tok)
            run_cfg = WorldModelRun(
                kind="nav", preset=cfg.wm_preset or cfg.preset, overrides=overrides,
                steps=cfg.wm_steps, batch_size=cfg.batch_size, lr=cfg.lr, seed=cfg.seed,
                log_every=100, ckpt_every=500,
            )  # fmt: skip
            run_dir = out / f"wm_{name}"
            train_world_model(
                str(tokenizers[name]), str(train_data), str(run_dir), run_cfg, progress=progress
            )
            world_models[name] = str(run_dir)
    if (
        world_models
        and "wm_eval" not in skip
        and time_left("evaluating world models on held-out layouts")
    ):
        report = cached(
            stages / "wm_eval.json", {**settings, "runs": sorted(world_models)},
            lambda: evaluate_world_models(list(world_models.values()), str(eval_data),
                                          str(out / "wm_eval")),
        )  # fmt: skip
        for name, m in zip(world_models, report["results"], strict=True):
            psnr, copy = m["rollout_psnr"], m.get("copy_last_psnr")  # (older caches: none)
            log(f"   {name:10s} next-frame token accuracy {m['one_step_token_accuracy']:.3f}, "
                f"rollout PSNR {psnr[0]:.2f} dB (step 1) .. {psnr[-1]:.2f} dB (step "
                f"{len(psnr)})")  # fmt: skip
            same = m.get("shuffled_action_same_tokens")  # (older caches: none)
            if same:
                log(f"   {'':10s} with another window's actions: {same[0]:.3f} of the step-1 "
                    f"tokens unchanged (1.0: the actions are ignored)")  # fmt: skip
            if copy:
                log(f"   {'':10s} copying the last frame instead: accuracy "
                    f"{m['copy_last_token_accuracy'][0]:.3f}, PSNR {copy[0]:.2f} .. "
                    f"{copy[-1]:.2f} dB")  # fmt: skip

    agent_config = AgentConfig(
        population=cfg.population, elites=min(5, cfg.population), rollouts=cfg.rollouts
    )
    rows = []
    for name, run_dir in world_models.items():
        if not time_left(f"planning with the {name} world model"):
            break
        r = cached(
            stages / f"plan_{name}.json", plan_settings,
            lambda run_dir=run_dir, name=name: evaluate_planning(
                run_dir, str(eval_data), str(out / f"plan_{name}"), config=agent_config,
                pairs=cfg.pairs, latency_repeats=cfg.latency_repeats, seed=cfg.seed,
            ),
        )  # fmt: skip
        rows.append({"tokenizer": name, **{k: v for k, v in r.items() if "per_pair" not in k}})
        log(f"   {name}: ATE {r['ate']:.3f} m, RPE {r['rpe']:.3f} m, plan "
            f"{r['plan_latency']['median_s'] * 1e3:.1f} ms")  # fmt: skip
        # after every row, so a run stopped later (deadline, kill) still leaves its table
        _write_table(out, rows, cfg)
    # closed loop after every open-loop row: its compile and episodes are the longest stage
    for row in rows:
        name = row["tokenizer"]
        wanted = cfg.closed_loop_on is None or name in cfg.closed_loop_on
        if not (wanted and cfg.closed_loop_episodes):
            continue
        if not time_left(f"closed loop with the {name} world model"):
            break
        row["closed_loop"] = cached(
            stages / f"closed_loop_{name}.json", settings,
            lambda name=name: evaluate_closed_loop(
                Agent.from_run(world_models[name], agent_config),
                episodes=cfg.closed_loop_episodes, steps=cfg.closed_loop_steps,
                seed=cfg.seed,
            ),
        )  # fmt: skip
        cl = row["closed_loop"]
        log(f"   {name}: closed-loop success {cl['success_rate']:.2f} over {cl['episodes']} "
            f"episodes")  # fmt: skip
        _write_table(out, rows, cfg)
    table = format_table(rows) if rows else ""
    seconds = time.monotonic() - t0
    log(f"== done in {seconds:.0f} s")
    return {
        "rows": rows,
        "table": table,
        "tokenizers": {k: str(v) for k, v in tokenizers.items()},
        "world_models": world_models,
        "seconds": seconds,
    }


def add_arguments(p: argparse.ArgumentParser, default_preset: str = "small") -> None:
    """The experiment's flags: ``--preset`` picks `PRESETS`, other flags override fields."""
    p.add_argument("--out", default="runs/compact_nav")
    p.add_argument("--preset", default=default_preset, choices=list(PRESETS),
                   help="settings preset (quickstart: tiny CPU run; small: one GPU)")  # fmt: skip
    p.add_argument("--model-preset", default=None, choices=["tiny", "small", "paper"],
                   help="tokenizer/world-model preset (default: the settings')")  # fmt: skip
    p.add_argument("--wm-preset", default=None, choices=["tiny", "small", "paper"])
    for name in ("episodes", "steps_per_episode", "heldout_episodes", "target_steps",
                 "tok_steps", "wm_steps", "batch_size", "seed", "max_wm_decode_steps", "pairs",
                 "population", "rollouts", "closed_loop_episodes", "closed_loop_steps",
                 "tokenizer_eval_frames", "latency_repeats"):  # fmt: skip
        p.add_argument("--" + name.replace("_", "-"), type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--tokens", type=int, nargs="+", default=None)
    p.add_argument("--wm-on", nargs="+", default=None, help="tokenizers to train WMs on")
    p.add_argument("--closed-loop-on", nargs="+", default=None)
    p.add_argument("--compact-set", nargs="+", default=None, metavar="KEY=VALUE",
                   help="CompACT tokenizer config overrides, e.g. features=target")  # fmt: skip
    p.add_argument("--wm-set", nargs="+", default=None, metavar="KEY=VALUE",
                   help="world-model config overrides on top of the preset's, e.g. "
                        "token_embed=digits")  # fmt: skip
    p.add_argument("--skip", nargs="+", default=None, choices=SKIPPABLE,
                   help="evaluation stages not to run")  # fmt: skip
    p.add_argument("--deadline", type=float, default=None, help="seconds; skip later stages")
    p.add_argument("--no-progress", action="store_true")


def config_from_args(args: argparse.Namespace) -> NavExperiment:
    """`PRESETS[args.preset]` with every flag that was given applied."""
    cfg = PRESETS[args.preset]
    changes = {}
    flags = {"preset": "model_preset", "compact_overrides": "compact_set",
             "wm_overrides": "wm_set"}  # fmt: skip
    for f in dataclasses.fields(NavExperiment):
        value = getattr(args, flags.get(f.name, f.name), None)
        if f.name == "compact_overrides" and value is not None:
            value = tuple(parse_key_values(value, "--compact-set").items())
        if f.name == "wm_overrides" and value is not None:  # on top of the preset's
            value = tuple({**dict(cfg.wm_overrides), **parse_key_values(value, "--wm-set")}.items())
        if value is not None:
            changes[f.name] = tuple(value) if isinstance(value, list) else value
    return dataclasses.replace(cfg, **changes)


def main(argv: list[str] | None = None) -> int:
    from wmplan import runtime

    runtime.configure()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        cfg = config_from_args(args)
        cfg.validate()
    except ValueError as e:
        p.error(str(e))
    result = run(cfg, args.out, progress=not args.no_progress)
    if result["table"]:
        print(result["table"])
    return 0
