"""XLA's FLOP count of the loop-free pieces of a plan, to check `wmplan.bench.flops` with.

`xla_flops(fn, *args)` is XLA's count of a jitted function: the `lowered` one (HLO before
optimisation; device-independent, cheap: nothing compiles, and abstract arguments cost no
memory), its matrix products alone (`hlo_dot_flops`, read from the HLO text) and, if asked,
the `compiled` one. XLA counts a `while` body once whatever its trip count, so only
loop-free pieces compare: one unmasking iteration from the history cache and a frame's
work before it, the history K/V and the conditioning (`check_nav`), a tokenizer's encoder
and one decoding pass (`check_tokenizer`). On GPU the compiled count undercounts large
batches (the matrix products that became cuBLAS custom calls are not counted;
benchmarks/RESULTS.md), so the suite records every count and trusts the analytic one.

Bytes, for programs that memory rather than matmuls bound: `bytes_accessed(compiled)` is
XLA's "bytes accessed" (every top-level instruction's operands and output, after fusion), and
`hlo_written_bytes(text)` sums the outputs of the compiled HLO's top-level instructions (what
each kernel writes to memory; fusion internals stay in registers), largest shapes first, to
say which tensors the traffic is. Both count a `while` body once, like the FLOPs.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from wmplan.bench.flops import (
    compact_decoder_pass,
    encode,
    nav_frame,
    nav_iteration,
    target_decode,
)


def _first(cost: Any) -> dict | None:
    if isinstance(cost, list | tuple):
        cost = cost[0] if cost else None
    return cost


_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?(\S+)\s*=\s*\w+\[([\d,]*)\]\S*\s+(\w[\w-]*)\((.*)$")
# the first operand: `name`, `%name` or, in newer HLO printers, `f32[2,3]{1,0} %name`
_OPERAND = re.compile(r"^\s*(?:\w+\[([\d,]*)\]\S*\s+)?%?([\w.\-]+)")
_CONTRACT = re.compile(r"lhs_contracting_dims=\{([\d,]*)\}")


def _dims(text: str) -> list[int]:
    return [int(d) for d in text.split(",") if d]


def hlo_dot_flops(hlo_text: str) -> float:
    """2 x (output size) x (contracted size) summed over the `dot`s of HLO text: XLA's
    matrix products alone, without its elementwise count (loop bodies counted once)."""
    shapes: dict[str, list[int]] = {}
    total = 0.0
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if not m:
            continue
        name, dims, op, rest = m.groups()
        shapes[name] = _dims(dims)
        if op != "dot":
            continue
        operand, contract = _OPERAND.match(rest), _CONTRACT.search(rest)
        lhs = None
        if operand:
            lhs = (
                _dims(operand.group(1))
                if operand.group(1) is not None
                else shapes.get(operand.group(2))
            )
        if lhs is None or contract is None:
            raise ValueError(f"cannot read the operands of HLO dot: {line.strip()[:200]}")
        k = math.prod(lhs[int(i)] for i in contract.group(1).split(",") if i)
        total += 2.0 * math.prod(shapes[name]) * k
    return total


_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "bf16": 2, "f16": 2, "s16": 2, "u16": 2}
_DTYPE_BYTES |= {"f32": 4, "s32": 4, "u32": 4, "f64": 8, "s64": 8, "u64": 8, "c64": 8}
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_ASSIGN = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_ARRAY = re.compile(r"(\w+)\[([\d,]*)\]")
_NOT_WRITTEN = ("parameter", "constant", "get-tuple-element", "bitcast", "tuple")


def _result_shapes(rhs: str) -> tuple[list[tuple[str, str]], str]:
    """([(dtype, dims), ...], op) of an instruction's right-hand side: one array shape, or a
    tuple of them `(f32[2]{0}, s8[4]{0}) custom-call(...)`. A custom call's trailing 1-D
    s8 / u8 element is its scratch workspace (cuBLAS, cuDNN: allocated, not written out,
    32 MiB a cuBLAS GEMM on an H100) and is left out."""
    if rhs.startswith("("):
        depth, end = 0, len(rhs)
        for pos, ch in enumerate(rhs):
            depth += {"(": 1, ")": -1}.get(ch, 0)
            if depth == 0:
                end = pos + 1
                break
        shapes, rest = rhs[:end], rhs[end:]
    else:
        head, _, rest = rhs.partition(" ")
        shapes = head
    op = re.match(r"\s*([\w-]+)", rest)
    arrays, op = _ARRAY.findall(shapes), op.group(1) if op else ""
    scratch = len(arrays) > 1 and arrays[-1][0] in ("s8", "u8") and "," not in arrays[-1][1]
    return (arrays[:-1] if op == "custom-call" and scratch else arrays), op


def _inner_computations(hlo_text: str) -> set[str]:
    """Names of the computations that run inside one kernel: fusion bodies (`calls=` of a
    `fusion`: XLA's `fused_computation*`, a GPU's `gemm_fusion_*_computation`, ...) and the
    scalar computations of reductions, sorts and scatters (`to_apply=`)."""
    inner = set(re.findall(r"to_apply=%?([\w.\-]+)", hlo_text))
    for line in hlo_text.splitlines():
        if " fusion(" in line:
            inner.update(re.findall(r"calls=%?([\w.\-]+)", line))
    return inner


def _top_level(hlo_text: str):
    """(name, rhs, shapes, op, top) of every instruction of compiled HLO text, in order; `top`
    is False inside fusion bodies and the scalar computations of reductions
    (`_inner_computations`), whose instructions run inside one kernel."""
    inner = _inner_computations(hlo_text)
    computation = ""
    for line in hlo_text.splitlines():
        header = _COMPUTATION.match(line)
        if header and not line[:1].isspace():
            computation = header.group(1)
            continue
        m = _ASSIGN.match(line)
        if m:
            name, rhs = m.groups()
            yield name, rhs, *_result_shapes(rhs), computation not in inner


def hlo_written_bytes(hlo_text: str, *, top: int = 8) -> dict[str, Any]:
    """{"total", "instructions", "by_shape": [[shape, bytes, count], ...]} of the outputs of
    the top-level instructions of compiled HLO text (not inside fusions or the scalar
    computations of reductions, `_top_level`; parameters, constants, tuples and bitcasts
    write nothing), the `top` largest shapes. "instructions" counts the writing
    instructions (kernels, loops), "count" the arrays (a multi-output fusion writes several)."""
    by_shape: dict[str, list[int]] = {}
    kernels = 0
    for _, _, shapes, op, is_top in _top_level(hlo_text):
        if not is_top or op in _NOT_WRITTEN:
            continue
        kernels += 1
        for dtype, dims in shapes:
            entry = by_shape.setdefault(f"{dtype}[{dims}]", [0, 0])
            entry[0] += _nbytes(dtype, dims)
            entry[1] += 1
    ranked = sorted(by_shape.items(), key=lambda kv: -kv[1][0])
    return {
        "total": sum(b for b, _ in by_shape.values()),
        "instructions": kernels,
        "by_shape": [[k, b, n] for k, (b, n) in ranked[:top]],
    }


_CONTROL = ("while", "call", "conditional")  # their bodies' instructions are counted instead


def _nbytes(dtype: str, dims: str) -> int:
    return math.prod(_dims(dims)) * _DTYPE_BYTES.get(dtype, 4)


def hlo_accessed_bytes(hlo_text: str) -> int:
    """Operand + output bytes of every top-level instruction of compiled HLO text (the scope
    of `hlo_written_bytes`; control flow counted through its bodies): XLA's "bytes accessed"
    rebuilt from the text, for backends whose cost analysis gives none (a deviceless GPU
    compile). Each operand counts in full, as XLA's own count does (a fusion that reads a
    slice or a gather's rows is over-counted)."""
    sizes: dict[str, int] = {}
    total = 0
    for name, rhs, shapes, op, is_top in _top_level(hlo_text):
        size = sum(_nbytes(t, d) for t, d in shapes)
        sizes[name] = size
        if not is_top or op in _NOT_WRITTEN or op in _CONTROL:
            continue
        args = re.search(re.escape(op) + r"\((.*?)\)", rhs)
        operands = re.findall(r"%([\w.\-]+)", args.group(1)) if args else []
        total += size + sum(sizes.get(o, 0) for o in operands)
    return total


def bytes_accessed(compiled: Any) -> float | None:
    """XLA's "bytes accessed" of a compiled program, or None where the backend has none."""
    return _or_none(lambda: float(_first(compiled.cost_analysis())["bytes accessed"]))


def xla_flops(fn, *args, compiled: bool = False) -> dict[str, float | None]:
    """XLA's FLOP count of `jax.jit(fn)(*args)`: {"lowered", "lowered_dots", "compiled"}.

    `lowered` is the analysis of the unoptimised HLO (no compile; what the program asks for,
    elementwise work included); `lowered_dots` its matrix products alone (`hlo_dot_flops`;
    convolutions are not in it); `compiled` (only when asked: it compiles) is the optimised
    program's, which on GPU misses the matrix products that became cuBLAS calls. None where
    the backend gives no count. Loop bodies are counted once (see the module docstring).
    """
    out: dict[str, float | None] = {"lowered": None, "lowered_dots": None, "compiled": None}
    lowered = jax.jit(fn).lower(*args)
    out["lowered"] = _or_none(lambda: float(_first(lowered.cost_analysis())["flops"]))
    out["lowered_dots"] = _or_none(lambda: hlo_dot_flops(lowered.as_text(dialect="hlo")))
    if compiled:
        cost = lambda: float(_first(lowered.compile().cost_analysis())["flops"])  # noqa: E731
        out["compiled"] = _or_none(cost)
    return out


def _or_none(count: Callable[[], float]) -> float | None:
    """`count()`, or None where the backend or jax version gives no count (cost analysis is
    optional, and its keys vary between backends)."""
    try:
        return count()
    except Exception:  # noqa: BLE001 - any failure means "no count", recorded as None
        return None


def nav_iteration_fn(wm: Any):
    """`(params, cache, cond, tokens) -> logits`: one loop-free unmasking iteration."""
    return lambda p, cache, cond, t: wm.logits_conditioned(p, cache, cond, t)


def history_fn(wm: Any):
    """`(params, history, action) -> (HistoryCache, FrameCondition)`: a frame's work before
    its unmasking iterations (the history K/V and the conditioning), loop-free."""
    return lambda p, h, a: (wm.history_cache(p, h), wm.condition(p, a))


def _abstract(shape, dtype) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(shape, jnp.dtype(dtype))


def check_nav(wm: Any, params: Any, batch: int = 1, *, compiled: bool = False) -> dict:
    """Analytic vs XLA FLOPs of one unmasking iteration and of a frame's work before it (the
    history K/V and the conditioning, "history") at `batch`.

    `params` may be abstract (`jax.eval_shape(wm.init, key)`): only shapes are needed, so
    large batches cost no memory unless `compiled`.

    Returns {"iteration": {"analytic", "lowered", "compiled", "ratio"}, "history": ...} with
    ratio = XLA lowered / analytic (a little above 1: XLA also counts elementwise work).
    """
    cfg = wm.config
    out = {}
    for name, fn, args in _nav_pieces(wm, params, batch):
        analytic = (
            sum(nav_iteration(cfg, batch).values())
            if name == "iteration"
            else nav_frame(cfg, batch)
        )
        x = xla_flops(fn, *args, compiled=compiled)
        ratio = x["lowered"] / analytic if x["lowered"] else None
        out[name] = {"analytic": analytic, **x, "ratio": ratio}
    return out


def _nav_pieces(wm: Any, params: Any, batch: int) -> list[tuple[str, Callable, tuple]]:
    """[(name, fn, abstract args)] of the two loop-free pieces of a nav rollout at `batch`:
    one unmasking iteration from the history cache and the frame's conditioning, and that
    frame's work before it ("history": the history K/V and the conditioning). `params` are
    taken as the rollout uses them (`inference_params`: weights in the compute dtype)."""
    cfg = wm.config
    tau, n = cfg.context, cfg.num_tokens
    params = jax.eval_shape(wm.inference_params, params)
    history = _abstract((batch, tau, n), jnp.int32)
    tokens = _abstract((batch, n), jnp.int32)
    action = _abstract((batch, cfg.action_dim), jnp.float32)
    cache, cond = jax.eval_shape(history_fn(wm), params, history, action)
    return [
        ("iteration", nav_iteration_fn(wm), (params, cache, cond, tokens)),
        ("history", history_fn(wm), (params, history, action)),
    ]


def nav_bytes(wm: Any, params: Any, batch: int, *, top: int = 8) -> dict[str, Any]:
    """XLA's bytes accessed of one unmasking iteration and of a frame's history K/V and
    conditioning at `batch` (each compiled alone from abstract arguments: nothing is
    allocated), and the largest tensors the iteration's kernels write: {"iteration",
    "history", "iteration_written"}.

    A rollout of H frames with S unmasking steps moves about H x (S x iteration + history)
    bytes; the loop bodies of the real rollout fuse alike (same ops, same shapes). XLA counts
    a gather as reading its whole operand, so the token-embedding table is in both counts in
    full although a lookup reads only its rows.
    """
    out: dict[str, Any] = {}
    for name, fn, args in _nav_pieces(wm, params, batch):
        compiled = jax.jit(fn).lower(*args).compile()
        out[name] = bytes_accessed(compiled)
        if name == "iteration":
            out["iteration_written"] = hlo_written_bytes(compiled.as_text(), top=top)
    return out


def check_tokenizer(tok: Any, params: Any, batch: int = 1, *, compiled: bool = False) -> dict:
    """Analytic vs XLA FLOPs of encoding and of one decoding pass (a compact tokenizer: one
    D_compact pass and, separately, the target decoder; XLA counts the MaskGIT loop body
    once, so the decode loop itself is not compared)."""
    size = tok.image_size
    images = _abstract((batch, size, size, 3), jnp.uint8)
    cfg = tok.config
    checks = [("encode", encode(tok, batch), tok.encode, (params, images))]
    if hasattr(cfg, "encoder"):  # compact: one D_compact pass, then the target decoder
        n, m, d = cfg.num_tokens, cfg.target.grid**2, len(cfg.levels)
        codes = _abstract((batch, n, d), jnp.float32)
        inputs = _abstract((batch, m), jnp.int32)
        checks.append(
            (
                "decoder_pass",
                compact_decoder_pass(cfg, batch),
                lambda p, c, t: tok.target_logits(p, c, t),
                (params, codes, inputs),
            )
        )
        target, target_params = tok.target, params["target"]
    else:
        target, target_params = tok, params
    tokens = _abstract((batch, target.num_tokens), jnp.int32)
    checks.append(
        (
            "target_decode",
            target_decode(target.config, batch),
            lambda p, t: target.decode_float(p, t),
            (target_params, tokens),
        )
    )
    out = {}
    for name, analytic, fn, args in checks:
        x = xla_flops(fn, *args, compiled=compiled)
        ratio = x["lowered"] / analytic if x["lowered"] else None
        out[name] = {"analytic": analytic, **x, "ratio": ratio}
    return out
