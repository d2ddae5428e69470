"""Pictures of the latency suite (matplotlib, Agg): written beside the JSON of a run.

* `breakdown`: per plan, the act and its parts (encode, rollout, decode, cost, rest) as
  grouped horizontal bars on a log axis (CompACT Fig. 1);
* `latency_vs_tokens`: act latency (median, p10-p90 bars) against tokens per frame, one line
  per (size, head, cost), the compute floor dashed;
* `sweep`: act latency against the swept setting, with the floor, and the plan's peak memory,
  one line per model size when a sweep ran over several;
* `bubble`: planning quality (ATE) against latency, bubble area = peak memory (CompACT
  Fig. 8), when a planning-quality JSON is given (`load_ate`); `ate_latency_bubbles` draws
  it, for the nav experiment too (`wmplan.eval.planning.plot_ate_latency`).
"""

from __future__ import annotations

import json
import pathlib
import re
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from wmplan.data.atomic import _atomic_write  # noqa: E402

_PARTS = ("encode", "rollout", "decode", "cost", "rest")


def _ok(rows: list[dict]) -> list[dict]:
    return [r for r in rows if not r.get("error") and r.get("act")]


def _label(r: dict) -> str:
    return f"{r['size']} {r['tokenizer']}-{r['tokens']} {r['head'][:4]} {r['cost']}"


def save_figure(fig, path: str | pathlib.Path) -> str:
    """Writes `fig` to `path` as a PNG through a temporary file, then closes it.

    `wmplan.data.atomic`'s write: a failed draw leaves neither a half-written picture nor
    the temporary file.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.tight_layout()
        _atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120))
    finally:
        plt.close(fig)
    return str(path)


def breakdown(rows: list[dict], path: str) -> str | None:
    """Grouped bars of act / parts per plan (ms, log axis)."""
    rows = _ok(rows)
    if not rows:
        return None
    fig, ax = plt.subplots(figsize=(10, 1.1 * len(rows) + 1.5))
    names = ("act", *_PARTS)
    height = 0.8 / len(names)
    for i, r in enumerate(rows):
        values = {"act": r["act"]["median_ms"], "rest": r.get("rest_ms")}
        for name in _PARTS[:-1]:
            t = (r.get("parts") or {}).get(name)
            values[name] = t["median_ms"] if t else None
        for j, name in enumerate(names):
            v = values.get(name)
            if v is not None and v > 0:  # rest can be < 0 within timing noise
                ax.barh(i + j * height, v, height, color=f"C{j}")
    ax.set_yticks([i + 0.4 - height / 2 for i in range(len(rows))], [_label(r) for r in rows])
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("ms per plan (log)")
    ax.set_title("Planning latency breakdown (one act; rest = CEM + overhead)")
    handles = [Patch(color=f"C{j}", label=name) for j, name in enumerate(names)]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return save_figure(fig, path)


def latency_vs_tokens(rows: list[dict], path: str) -> str | None:
    """Act latency vs tokens per frame, one line per (size, head, cost, dtype)."""
    rows = _ok(rows)
    if not rows:
        return None
    fig, ax = plt.subplots(figsize=(7, 4.5))
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["size"], r["head"], r["cost"], r["dtype"]), []).append(r)
    for i, (key, rs) in enumerate(sorted(groups.items())):
        rs = sorted(rs, key=lambda r: r["tokens"])
        x = [r["tokens"] for r in rs]
        y = [r["act"]["median_ms"] for r in rs]
        err = [
            [v - r["act"]["p10_ms"] for v, r in zip(y, rs, strict=True)],
            [r["act"]["p90_ms"] - v for v, r in zip(y, rs, strict=True)],
        ]
        ax.errorbar(x, y, yerr=err, marker="o", color=f"C{i}", label=" ".join(key), capsize=3)
        floor = [(r.get("floor") or {}).get("floor_ms") for r in rs]
        if all(f is not None for f in floor):
            ax.plot(x, floor, "--", color=f"C{i}", alpha=0.6)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("tokens per frame")
    ax.set_ylabel("ms per plan (dashed: FLOPs / matmul ceiling)")
    ax.legend(fontsize=8)
    ax.set_title("Plan latency vs tokens")
    return save_figure(fig, path)


def sweep_lines(rows: list[dict], name: str) -> tuple[list, dict[str, list[tuple]]]:
    """The swept values in run order and, per line (model size; one line for the size
    sweep), its points as (x, row): x is the value if numeric, else its index in `values`."""
    values = list(dict.fromkeys(r["sweep_value"] for r in rows))
    numeric = all(isinstance(v, int | float) for v in values)
    at = {v: (v if numeric else i) for i, v in enumerate(values)}
    groups: dict[str, list[tuple]] = {}
    for r in rows:
        key = "all" if name == "size" else r["size"]
        groups.setdefault(key, []).append((at[r["sweep_value"]], r))
    return values, groups


def sweep(rows: list[dict], name: str, path: str) -> str | None:
    """Act latency (and floor) and peak memory against the swept setting `name`.

    One line per model size when a sweep ran over several (`--preset small paper`), the
    swept values on one shared axis.
    """
    rows = [r for r in _ok(rows) if r.get("sweep") == name]
    if not rows:
        return None
    values, groups = sweep_lines(rows, name)
    numeric = all(isinstance(v, int | float) for v in values)
    several = len(groups) > 1
    fig, (ax, mem) = plt.subplots(1, 2, figsize=(10, 4))
    for i, (size, points) in enumerate(groups.items()):
        tag = f"{size}: " if several else ""
        x = [xi for xi, _ in points]
        rs = [r for _, r in points]
        y = [r["act"]["median_ms"] for r in rs]
        err = [
            [v - r["act"]["p10_ms"] for v, r in zip(y, rs, strict=True)],
            [r["act"]["p90_ms"] - v for v, r in zip(y, rs, strict=True)],
        ]
        ax.errorbar(
            x, y, yerr=err, marker="o", capsize=3, color=f"C{i}",
            label=f"{tag}measured (median, p10-p90)",
        )  # fmt: skip
        floor = [(r.get("floor") or {}).get("floor_ms") for r in rs]
        if all(f is not None for f in floor):
            ax.plot(x, floor, "--", color=f"C{i}", alpha=0.7, label=f"{tag}floor: FLOPs / ceiling")
        total = [r["act"]["memory"]["total"] for r in rs]
        if all(t is not None for t in total):
            mem.plot(
                x, [t / 2**20 for t in total], marker="s", color=f"C{i}",
                label=f"{tag}XLA memory analysis",
            )  # fmt: skip
        peaks = [(xi, r.get("device_peak_bytes")) for xi, r in zip(x, rs, strict=True)]
        peaks = [(xi, p) for xi, p in peaks if p is not None]
        if peaks:
            mem.plot(
                [xi for xi, _ in peaks], [p / 2**20 for _, p in peaks], "^", color=f"C{i}",
                alpha=0.6, label=f"{tag}device peak",
            )  # fmt: skip
    for a in (ax, mem):
        a.set_xlabel(name)
        if numeric and min(values) > 0 and max(values) / min(values) >= 8:
            a.set_xscale("log", base=2)
        if not numeric:
            a.set_xticks(list(range(len(values))), [str(v) for v in values])
        a.legend(fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("ms per plan")
    mem.set_ylabel("MiB per plan")
    base = rows[0]
    sizes = "/".join(groups) if several else ("" if name == "size" else base["size"])
    what = [sizes, f"{base['tokenizer']}-{base['tokens']}", base["head"], base["cost"]]
    what = " ".join(w for w in what if w)
    fig.suptitle(f"sweep {name}: {what} (device: {base.get('device', '')})")
    return save_figure(fig, path)


def load_ate(path: str | pathlib.Path) -> dict[tuple[str, int], float]:
    """ATE per (tokenizer kind, tokens) from a `planning_summary.json` (a list of rows with
    "tokenizer" such as "target" / "compact16", "num_tokens" or "tokens", and "ate"), or
    {"rows": [...]} of such rows."""
    data = json.loads(pathlib.Path(path).read_text())
    rows = data.get("rows", data) if isinstance(data, dict) else data
    out = {}
    for r in rows:
        kind = re.sub(r"\d+$", "", str(r["tokenizer"]))
        out[(kind, int(r.get("num_tokens", r.get("tokens"))))] = float(r["ate"])
    return out


def ate_latency_bubbles(
    points: list[tuple[str, float, float, int]],
    path: str | pathlib.Path,
    *,
    title: str = "ATE vs planning latency; bubble area = peak memory",
    lines: tuple[tuple[str, float], ...] = (),
) -> str | None:
    """CompACT Fig. 8: `points` (label, ms per plan, ATE m, memory bytes or 0) as bubbles of
    area ~ memory on a log latency axis, `lines` (label, ATE) as horizontal references.
    Returns the path written, or None without points."""
    if not points:
        return None
    biggest = max(m for *_, m in points) or 1
    fig, ax = plt.subplots(figsize=(7, 5))
    for i, (label, ms, a, m) in enumerate(points):
        ax.scatter(ms, a, s=80 + 2000 * m / biggest, alpha=0.5, color=f"C{i}")
        mem = f"\n{m / 2**30:.2f} GiB" if m >= 2**30 else f"\n{m / 2**20:.0f} MiB" if m else ""
        ax.annotate(label + mem, (ms, a), fontsize=7, ha="center", va="center")
    for (label, a), style in zip(lines, (":", "--", "-."), strict=False):
        ax.axhline(a, ls=style, lw=1, color="gray", label=label)
    if lines:
        ax.legend(fontsize=7)
    ax.set_xscale("log")
    ax.margins(0.2)
    ax.set_xlabel("ms per plan (log)")
    ax.set_ylabel("ATE (m)")
    ax.set_title(title, fontsize=9)
    return save_figure(fig, path)


def bubble(rows: list[dict], ate: dict[tuple[str, int], float], path: str) -> str | None:
    """ATE vs plan latency of `bench planning` rows, bubble area ~ peak memory (CompACT
    Fig. 8); rows without an ATE in `ate` are left out."""
    points = [
        (_label(r), r["act"]["median_ms"], ate[(r["tokenizer"], r["tokens"])],
         r.get("device_peak_bytes") or r["act"]["memory"]["total"] or 0)
        for r in _ok(rows)
        if (r["tokenizer"], r["tokens"]) in ate
    ]  # fmt: skip
    return ate_latency_bubbles(points, path)


def planning_plots(report: dict[str, Any], prefix: str, ate_json: str | None = None) -> list:
    """The pictures of a `bench planning` report; returns the paths written."""
    rows = [{**r, "device": report.get("device")} for r in report["results"]]
    paths = [
        breakdown(rows, prefix + "breakdown.png"),
        latency_vs_tokens(rows, prefix + "tokens.png"),
    ]
    if ate_json:
        paths.append(bubble(rows, load_ate(ate_json), prefix + "bubble.png"))
    return [p for p in paths if p]
