"""The printed table of plan rows (`bench planning`, `bench sweep`): one line a plan with
the act's median and p10-p90, its parts, TFLOP per plan, the floor (FLOPs / ceiling), the
measured time over the floor, the fraction of the ceiling reached, the GB the rollouts move
and the fraction of the measured bandwidth that is at the act's time, XLA's memory analysis
and the compile time."""

from __future__ import annotations

import math

_COLUMNS = (
    "size",
    "tok",
    "kind",
    "head",
    "cost",
    "act ms",
    "p10-p90",
    "encode",
    "rollout",
    "decode",
    "cost ms",
    "rest",
    "TFLOP",
    "floor ms",
    "x floor",
    "% ceil",
    "GB roll",
    "% bw",
    "mem MiB",
    "compile s",
)


def header() -> str:
    widths = (6, 4, 7, 10, 6, 9, 15, 8, 9, 9, 8, 8, 8, 9, 7, 6, 8, 5, 8, 9)
    return " ".join(
        f"{c:>{w}s}" if i >= 5 else f"{c:{w}s}"
        for i, (c, w) in enumerate(zip(_COLUMNS, widths, strict=True))
    )


def _ms(t: dict | None) -> str:
    return f"{t['median_ms']:.2f}" if t else "-"


def _num(x: float | None, fmt: str) -> str:
    return format(x, fmt) if x is not None and math.isfinite(x) else "-"


def line(r: dict) -> str:
    head = r["head"] + ("+cudnn" if r.get("attention") == "cudnn" else "")
    lead = f"{r['size']:6s} {r['tokens']:4d} {str(r['tokenizer']):7s} {head:10s} {r['cost']:6s}"
    if r["error"]:
        return f"{lead} error: {r['error'][:200]}"
    a, p = r["act"], r["parts"] or {}
    spread = f"{a['p10_ms']:.2f}-{a['p90_ms']:.2f}"
    mem = r["act"]["memory"]["total"]
    fl = r["floor"]
    pct = fl["fraction"] * 100 if fl["fraction"] is not None else None
    moved = (r.get("bytes") or {}).get("rollout")
    bw = (r.get("memory_floor") or {}).get("fraction")
    return (
        f"{lead} {a['median_ms']:9.2f} {spread:>15s} {_ms(p.get('encode')):>8s} "
        f"{_ms(p.get('rollout')):>9s} {_ms(p.get('decode')):>9s} {_ms(p.get('cost')):>8s} "
        f"{_num(r['rest_ms'], '.2f'):>8s} {r['flops']['total'] / 1e12:8.3f} "
        f"{_num(fl['floor_ms'], '.3f'):>9s} {_num(fl['over_floor'], '.1f'):>7s} "
        f"{_num(pct, '.1f'):>6s} {_num(moved / 1e9 if moved else None, '.2f'):>8s} "
        f"{_num(bw * 100 if bw is not None else None, '.0f'):>5s} "
        f"{_num(mem / 2**20 if mem else None, '.0f'):>8s} "
        f"{a['compile_s']:9.1f}"
    )
