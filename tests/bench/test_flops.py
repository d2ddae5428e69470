"""The FLOP counter against a hand count and against XLA's own count (CPU, batch 1 and 3).

XLA's matrix products (`dot`s of the lowered HLO) must equal the analytic count exactly; its
total count is a little higher because it also counts elementwise work (LayerNorm, GELU,
softmax, modulate, residuals, biases) at ~1 FLOP an element: O(C) a token against the
matmuls' O(C^2), so a few per cent at width 32 and well under 1 % at 384.
"""

import jax
import jax.numpy as jnp
import pytest

from wmplan.bench import flops, xla
from wmplan.planning.agent import AgentConfig
from wmplan.tokenizers import registry as tok_registry
from wmplan.world_models import registry as wm_registry

_KEY = jax.random.key(0)


def _abstract(init, *args):
    return jax.eval_shape(init, *args)


def test_one_layer_by_hand():
    # N = 4 tokens, tau = 2 (S = 8 history tokens), C = 8, F = 16, one block, A = 3,
    # factorised head over levels (2, 2): 4 outputs a token.
    wm = wm_registry.make_world_model(
        "nav",
        "tiny",
        num_tokens=4,
        context=2,
        dim=8,
        mlp_dim=16,
        depth=1,
        heads=2,
        levels=(2, 2),
        vocab_size=4,
        head="factorized",
    )
    parts = flops.nav_iteration(wm.config, batch=1)
    assert parts == {
        "self_proj": 4 * 2 * 4 * 8 * 8,  # 2048: Q, K, V, out over 4 tokens
        "self_attn": 2 * (2 * 4 * 4 * 8),  # 512: scores 4x4 per channel, then values
        "cross_proj": 2 * 2 * 4 * 8 * 8,  # 1024: query + out
        "cross_attn": 2 * (2 * 4 * 8 * 8),  # 1024: 4 queries x 8 history keys
        "mlp": 2 * 2 * 4 * 8 * 16,  # 2048
        "head": 2 * 4 * 8 * 4,  # 256
    }
    assert sum(parts.values()) == 6_912
    assert flops.nav_condition(wm.config, batch=1) == {  # once a frame, not an iteration
        "cond": 2 * (3 * 8 + 8 * 8) + 2 * (256 * 8 + 8 * 8),  # 4400: action + time MLPs
        "modulation": 2 * 8 * 72 + 2 * 8 * 16,  # 1408: 9 chunks in the block, 2 final
    }
    assert flops.nav_history(wm.config, batch=1) == 2 * 8 * 8 * 16  # K and V of 8 tokens
    assert flops.nav_frame(wm.config, batch=1) == 2048 + 5808
    assert flops.nav_rollout(wm.config, 1, horizon=3, steps=2)["total"] == 3 * (7856 + 2 * 6912)
    check = xla.check_nav(wm, _abstract(wm.init, _KEY), batch=1)
    assert check["iteration"]["lowered_dots"] == 6_912
    assert check["history"]["lowered_dots"] == 7856


@pytest.mark.parametrize(
    "preset, overrides, max_ratio",
    [
        ("tiny", {}, 1.10),  # width 32: ~8 % elementwise in the history; the head dominates
        ("tiny", {"head": "factorized"}, 1.10),
        (
            "tiny",
            dict(depth=2, dim=128, mlp_dim=512, heads=4, num_tokens=16, head="factorized"),
            1.03,
        ),
    ],
)
def test_nav_against_xla(preset, overrides, max_ratio):
    wm = wm_registry.make_world_model("nav", preset, **overrides)
    params = _abstract(wm.init, _KEY)
    for batch in (1, 3):
        check = xla.check_nav(wm, params, batch=batch, compiled=batch == 1)
        for name, c in check.items():
            assert c["lowered_dots"] == c["analytic"], (name, batch)
            assert 1.0 <= c["ratio"] <= max_ratio, (name, batch, c["ratio"])
            if batch == 1:  # the optimised program's count (CPU: sane, close to the lowered)
                assert 1.0 <= c["compiled"] / c["analytic"] <= max_ratio + 0.05, name


@pytest.mark.parametrize("kind", ["target", "compact"])
def test_tokenizers_against_xla(kind):
    tok = tok_registry.make_tokenizer(kind, "tiny")
    images = jax.ShapeDtypeStruct((1, tok.image_size, tok.image_size, 3), jnp.uint8)
    check = xla.check_tokenizer(tok, _abstract(tok.init, _KEY, images))
    for name, c in check.items():
        # conv taps on the zero padding are not counted, as in XLA; GroupNorm etc. is extra
        assert 1.0 <= c["ratio"] <= 1.10, (name, c)
    if kind == "compact":  # D_compact has no convolutions: its products are all dots
        assert check["decoder_pass"]["lowered_dots"] == check["decoder_pass"]["analytic"]


def test_taps_and_hlo_dots():
    assert flops._taps(8, 3) == 22  # 8 outputs x 3 taps, minus one at each border
    assert flops._taps(8, 3, stride=2) == 11  # 4 outputs, padding (0, 1): the last tap reads it
    assert flops._taps(8, 1) == 8
    x = jax.ShapeDtypeStruct((2, 3, 4), jnp.float32)
    w = jax.ShapeDtypeStruct((4, 5), jnp.float32)
    got = xla.xla_flops(lambda a, b: jnp.einsum("bij,jk->bik", a, b), x, w)
    assert got["lowered_dots"] == 2 * 2 * 3 * 4 * 5
    # both HLO printers: operands by name (shapes on their own lines) or with inline shapes
    by_name = "  a = f32[2,3]{1,0} parameter(0)\n  ROOT d = f32[2,5]{1,0} dot(a, b), " + (
        "lhs_contracting_dims={1}, rhs_contracting_dims={0}"
    )
    inline = "  %d = f32[2,5]{1,0} dot(f32[2,3]{1,0} %a, f32[3,5]{1,0} %b), " + (
        "lhs_contracting_dims={1}, rhs_contracting_dims={0}"
    )
    assert xla.hlo_dot_flops(by_name) == xla.hlo_dot_flops(inline) == 2 * 2 * 3 * 5


def test_hlo_written_bytes():
    """What the top-level kernels write: outputs of fusions and loops, not the fused insides,
    the reducers' scalars or the parameters; a tuple result counts each of its arrays."""
    x, w = jnp.ones((64, 32)), jnp.ones((32, 128))
    c = jax.jit(lambda a, b: jnp.tanh(a @ b).sum(0)).lower(x, w).compile()
    got = xla.hlo_written_bytes(c.as_text())
    assert got["total"] == 128 * 4 and got["by_shape"] == [["f32[128]", 512, 1]]
    assert xla.bytes_accessed(c) >= (64 * 32 + 32 * 128 + 128) * 4  # reads both inputs once
    text = "\n".join(
        [
            "%fused_computation (p: f32[4]) -> f32[4] {",
            "  %p = f32[4]{0} parameter(0)",
            "  ROOT %e = f32[4]{0} exponential(%p)",
            "}",
            "ENTRY %main (a: f32[4]) -> (f32[4], s8[16]) {",
            "  %a = f32[4]{0} parameter(0)",
            "  %f = f32[4]{0} fusion(%a), kind=kLoop, calls=%fused_computation",
            '  %cc = (bf16[2,8]{1,0}, s8[16]{0}) custom-call(%f), custom_call_target="x"',
            "  ROOT %t = (f32[4]{0}, s8[16]{0}) tuple(%f, %cc)",
            "}",
        ]
    )
    got = xla.hlo_written_bytes(text, top=2)
    # the custom call's trailing s8[16] is its workspace (scratch), not an output it writes
    assert got["total"] == 16 + 32 and got["instructions"] == 2
    assert got["by_shape"] == [["bf16[2,8]", 32, 1], ["f32[4]", 16, 1]]
    # operands + outputs: the fusion reads a (16) and writes f (16); the custom call reads f
    # (16) and writes 32; the fused insides and the root tuple count nothing
    assert xla.hlo_accessed_bytes(text) == (16 + 16) + (16 + 32)
    # on a real compile it is XLA's own count wherever that one is exact (no gathers, slices)
    assert xla.hlo_accessed_bytes(c.as_text()) == xla.bytes_accessed(c)


def test_rollout_bytes():
    """XLA's bytes of the rollout's two pieces grow with the batch, and a plan's total is
    I x H x (S x iteration + history)."""
    from wmplan.bench.models import ModelSpec, build
    from wmplan.bench.planning import PlanSpec, rollout_bytes

    m = build(ModelSpec(size="tiny", tokens=8, head="factorized"))
    params = _abstract(lambda: m.wm_params)
    one, many = xla.nav_bytes(m.wm, params, 1), xla.nav_bytes(m.wm, params, 16)
    weights = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(params))
    for name in ("iteration", "history"):
        assert 0 < one[name] < many[name], name
    assert one["iteration"] > weights / 4  # the iteration reads the blocks' weights
    assert 0 < many["iteration_written"]["total"] < many["iteration"]
    spec = PlanSpec(models=m.spec, population=4, rollouts=4, horizon=3, iterations=2)
    b = rollout_bytes(m, spec)
    assert b["iteration"] == many["iteration"] and b["steps"] == m.wm.config.num_decode_steps
    assert b["rollout"] == 2 * 3 * (b["steps"] * b["iteration"] + b["history"])


def test_plan_sums_its_parts():
    tok = tok_registry.make_tokenizer("compact", "tiny")
    wm = wm_registry.for_tokenizer("nav", "tiny", tok, 3)
    cfg = AgentConfig(population=4, elites=2, rollouts=2, horizon=3, iterations=2, cost="pixel")
    f = flops.plan(tok, wm, cfg, agents=5)
    rows = 5 * 4 * 2
    roll = flops.nav_rollout(wm.config, rows, 3)
    assert f.rollout == 2 * roll["total"]  # two CEM iterations
    assert f.encode == flops.compact_encode(tok.config, 5)
    assert f.decode == 2 * flops.compact_decode(tok.config, rows)  # the final frames only
    assert f.total == f.encode + f.rollout + f.decode
    latent = flops.plan(tok, wm, AgentConfig(cost="latent"))
    assert latent.decode == 0.0
