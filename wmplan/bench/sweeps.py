"""Sweeps of one plan setting at a time: latency, FLOPs, floor and memory per value.

From a base plan (`--preset`, `--tokens`, `--heads`, `--costs`, CEM sizes; default `small`,
16 tokens, full head, latent cost, N = 80, M = 3, H = 8) each sweep changes one setting
(values in `wmplan.bench.cli.SWEEP_DEFAULTS`, or `--values`):

* `population` N (20 ... 640), `rollouts` M, `horizon` H, `wm_steps` (unmasking iterations
  a frame), `size` (small -> paper -> scaled, the 750M-class model of CompACT Sec. K);
* `agents`: B agents planning at once, a `vmap` of `act_with` (1 ... 64);
* `precision`: f32 vs bf16 compute (`NavConfig.dtype` and the tokenizer's; FSQ stays f32),
  with the bf16 plan's agreement with the f32 plan under the same keys (`agreement`): the
  fraction of keys where both pick the same candidate, the executed action's difference and
  the rank correlation of the candidates' costs. With random weights the logits are nearly
  uniform, so sampling amplifies tiny differences: pass `--wm-run` (a trained world-model
  run) for an agreement that means something.

Each value is one `bench_plan` row (act only: no parts) with `sweep` / `sweep_value` set;
JSON `sweep_<name>.json` and picture `sweep_<name>.png` per sweep.

    wmplan bench sweep --sweeps population rollouts horizon wm_steps --out runs/bench/sweeps
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import jax
import numpy as np

from wmplan.bench import table, timing
from wmplan.bench.models import Models, ModelSpec, build
from wmplan.bench.planning import (
    bench_plan,
    error_row,
    measure_ceiling,
    model_spec,
    plan_spec,
    settings_from_args,
)

MODEL_FIELDS = {"wm_steps": "wm_steps", "size": "size", "precision": "dtype"}
PLAN_FIELDS = {
    "population": "population",
    "rollouts": "rollouts",
    "horizon": "horizon",
    "agents": "agents",
}


def parse_values(name: str, values: list | None) -> list:
    from wmplan.bench.cli import SWEEP_DEFAULTS

    values = SWEEP_DEFAULTS[name] if values is None else values
    return [str(v) if name in ("size", "precision") else int(v) for v in values]


def point(args, name: str, value: Any, size: str, tokens: int, head: str, cost: str):
    """(ModelSpec, PlanSpec) of one sweep value."""
    mspec = model_spec(args, size, tokens, head)
    if name in MODEL_FIELDS:
        mspec = dataclasses.replace(mspec, **{MODEL_FIELDS[name]: value})
    plan_changes = {PLAN_FIELDS[name]: value} if name in PLAN_FIELDS else {}
    return mspec, plan_spec(args, mspec, cost, **plan_changes)


def trained_models(run_dir: str, dtype: str) -> Models:
    """A trained world-model run's models at compute `dtype` (parameters unchanged)."""
    from wmplan.train.world_model import load_world_model

    wm, wm_params, tok, tok_params = load_world_model(run_dir)
    wm = type(wm)(dataclasses.replace(wm.config, dtype=dtype))
    cfg = dataclasses.replace(tok.config, dtype=dtype)
    if hasattr(cfg, "encoder"):
        cfg = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, dtype=dtype))
    kind = "compact" if hasattr(cfg, "encoder") else "target"
    spec = ModelSpec(size="small", tokens=int(wm.num_tokens), head=wm.config.head, dtype=dtype)
    return Models(spec, kind, type(tok)(cfg), tok_params, wm, wm_params, label=str(run_dir))


def _ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x, kind="stable"), kind="stable").astype(np.float64)


def agreement(ref: dict, other: dict, keys: int, seed: int) -> dict[str, Any]:
    """How often `other`'s plan matches `ref`'s under the same keys (module docstring).

    `ref` / `other` are `bench_plan`'s `shared["act"]` of each: the compiled act and its
    arguments (params, state, obs, key); the key is replaced.
    """
    same, diffs, corr = [], [], []
    for k in jax.random.split(jax.random.key(seed + 7), keys):
        outs = []
        for act in (ref, other):
            params, state, obs, _ = act["args"]
            outs.append(jax.device_get(act["compiled"](params, state, obs, k)))
        (a, _, ia), (b, _, ib) = outs
        same.append(int(ia["best_index"]) == int(ib["best_index"]))
        diffs.append(float(np.linalg.norm(np.asarray(a) - np.asarray(b))))
        ca, cb = np.asarray(ia["candidate_costs"]), np.asarray(ib["candidate_costs"])
        ok = np.isfinite(ca) & np.isfinite(cb)
        if ok.sum() > 2 and np.ptp(ca[ok]) > 0 and np.ptp(cb[ok]) > 0:
            corr.append(float(np.corrcoef(_ranks(ca[ok]), _ranks(cb[ok]))[0, 1]))
    return {
        "keys": keys,
        "same_best_index": float(np.mean(same)),
        "action_l2_mean": float(np.mean(diffs)),
        "action_l2_max": float(np.max(diffs)),
        "cost_rank_corr_mean": float(np.mean(corr)) if corr else None,
    }


def _models_for(args, name: str, mspec: ModelSpec, built: dict) -> Models:
    """The models of `mspec`, built or reused: one set alive at a time; the precision sweep's
    dtypes share the weights of the same models (or load `--wm-run`)."""
    if mspec in built:
        return built[mspec]
    prev = next(iter(built.items()), None)
    same_but_dtype = prev is not None and dataclasses.replace(prev[0], dtype=mspec.dtype) == mspec
    like = prev[1] if same_but_dtype else None
    built.clear()
    jax.clear_caches()
    if name == "precision" and args.wm_run:
        built[mspec] = trained_models(args.wm_run, mspec.dtype)
    else:
        built[mspec] = build(mspec, args.seed, like)
    return built[mspec]


def run_sweep(args, name: str, st, report: dict, json_path) -> list[dict]:
    """The rows of one sweep (every size / tokens / head / cost of the base, each value)."""
    values = parse_values(name, args.values if len(args.sweeps) == 1 else None)
    sizes = args.presets[:1] if name == "size" else args.presets
    rows, built = [], {}
    for size, tokens, head, cost in itertools.product(sizes, args.tokens, args.heads, args.costs):
        ref = None  # precision: the first value's (float32) compiled act
        for value in values:
            mspec, spec = point(args, name, value, size, tokens, head, cost)
            shared: dict = {}
            try:
                row = bench_plan(_models_for(args, name, mspec, built), spec, st, shared)
            except Exception as e:  # e.g. out of memory at init
                row = error_row(e, size=size, tokens=tokens, head=head, cost=cost)
            row.update(sweep=name, sweep_value=value)
            if name == "precision" and "act" in shared and spec.agents == 1:
                if ref is None:
                    ref = shared["act"]
                else:
                    row["agreement"] = {
                        **agreement(ref, shared["act"], args.agreement_keys, args.seed),
                        "weights": "trained" if args.wm_run else "random",
                    }
            rows.append(row)
            print(f"{name}={value!s:8s} " + table.line(row), flush=True)
            report["results"] = rows
            timing.write_json(report, json_path)
    return rows


def run(args) -> dict[str, dict]:
    """`wmplan bench sweep`: one JSON and one picture per sweep."""
    from wmplan.bench import plots

    header = timing.report_header()
    print(f"device: {header['device']} ({header['platform']}), jax {header['jax']}", flush=True)
    ceiling = measure_ceiling(args)
    st = dataclasses.replace(settings_from_args(args, ceiling), breakdown_max_s=0.0)
    reports = {}
    for name in args.sweeps:
        json_path, prefix = timing.output_paths(args.out, f"sweep_{name}")
        report = {
            **header,
            "args": timing.arguments(args),
            "sweep": name,
            "ceiling": ceiling,
            "results": [],
        }
        print(f"{'':9s}{table.header()}", flush=True)
        rows = run_sweep(args, name, st, report, json_path)
        if json_path:
            device_rows = [{**r, "device": header["device"]} for r in rows]
            report["plots"] = [
                p for p in [plots.sweep(device_rows, name, prefix[:-1] + ".png")] if p
            ]
            timing.write_json(report, json_path)
            print("wrote", json_path, *report["plots"], sep="\n  ")
        reports[name] = report
    return reports


def main(argv=None) -> dict:
    from wmplan.bench import cli

    return run(cli.parser("sweep").parse_args(argv))
