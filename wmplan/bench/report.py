"""`wmplan bench report`: merge the JSON of several `bench planning` runs (one device call
each, e.g. one per token count) into one table, one JSON and one set of pictures.

Rows keep their own ceilings and floors; runs from different devices or jax versions are
refused unless `--allow-mixed` (their timings do not compare).
"""

from __future__ import annotations

import json
import pathlib

from wmplan.bench import table, timing


def merge(paths: list[str], allow_mixed: bool = False) -> dict:
    """One planning report holding the rows of every report in `paths` (in order)."""
    reports = [json.loads(pathlib.Path(p).read_text()) for p in paths]
    if not reports:
        raise ValueError("inputs: no planning JSON given")
    kinds = {(r.get("device"), r.get("jax")) for r in reports}
    if len(kinds) > 1 and not allow_mixed:
        raise ValueError(f"inputs come from different devices / jax versions {sorted(kinds)}; "
                         f"pass --allow-mixed to merge them anyway")  # fmt: skip
    merged = {k: v for k, v in reports[0].items() if k not in ("results", "plots", "args")}
    merged["inputs"] = [str(p) for p in paths]
    merged["results"] = [row for r in reports for row in r.get("results", [])]
    merged["closed_loop"] = next((r["closed_loop"] for r in reports if r.get("closed_loop")), None)
    return merged


def run(args) -> dict:
    from wmplan.bench import plots

    report = merge(args.inputs, args.allow_mixed)
    print(f"device: {report.get('device')}, jax {report.get('jax')}; {len(args.inputs)} runs")
    print(table.header())
    for row in report["results"]:
        print(table.line(row))
    json_path, prefix = timing.output_paths(args.out, "planning")
    if json_path:
        report["plots"] = plots.planning_plots(report, prefix, ate_json=args.ate_json)
        timing.write_json(report, json_path)
        print("wrote", json_path, *report["plots"], sep="\n  ")
    return report
