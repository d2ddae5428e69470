"""Token embeddings over FSQ ids: the digit embedding by hand, the extra (mask) ids, config
validation, checkpoint-compatible "table" parameters, and the reason for "digits": a readout
trained on some codes carries over to codes it never saw."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wmplan.nn.token_embed import DigitEmbed, check_token_embed, token_embedding
from wmplan.world_models import manip_config, nav_config
from wmplan.world_models.manip import ManipWorldModel
from wmplan.world_models.nav import NavWorldModel

_LEVELS = (4, 3)  # V = 12; id = d0 + 4 d1


def test_digit_embedding_is_the_sum_of_its_channel_rows():
    embed = DigitEmbed(_LEVELS, 5, extra=2)
    ids = jnp.array([[0, 5, 11], [12, 13, 7]])  # 12, 13: the two extra ids
    params = embed.init(jax.random.key(0), ids)["params"]
    table, extra = np.asarray(params["digits"]), np.asarray(params["extra"])
    assert table.shape == (4 + 3, 5) and extra.shape == (2, 5)
    out = np.asarray(embed.apply({"params": params}, ids))
    assert out.shape == (2, 3, 5)
    row = lambda i: table[i % 4] + table[4 + i // 4]  # noqa: E731  (digits d0, d1)
    for got, i in ((out[0, 0], 0), (out[0, 1], 5), (out[0, 2], 11), (out[1, 2], 7)):
        np.testing.assert_allclose(got, row(i), rtol=1e-6)
    np.testing.assert_allclose(out[1, 0], extra[0], rtol=1e-6)
    np.testing.assert_allclose(out[1, 1], extra[1], rtol=1e-6)


def test_validation_names_the_field():
    check_token_embed("X", "table", None, 7)  # a table needs no levels
    with pytest.raises(ValueError, match=r"X\.token_embed must be one of"):
        check_token_embed("X", "codes", _LEVELS, 12)
    with pytest.raises(ValueError, match=r"X\.levels must be given"):
        check_token_embed("X", "digits", None, 12)
    with pytest.raises(ValueError, match=r"X\.levels must satisfy prod\(levels\) == vocab_size"):
        check_token_embed("X", "digits", _LEVELS, 13)
    with pytest.raises(ValueError, match=r"NavConfig\.token_embed"):
        nav_config.preset("tiny", vocab_size=12, levels=_LEVELS, token_embed="Digits")
    with pytest.raises(ValueError, match=r"ManipConfig\.levels must satisfy"):
        manip_config.ManipConfig(vocab_size=13, levels=_LEVELS, token_embed="digits")


def test_world_models_keep_table_parameters_and_take_digits():
    """ "table" is the plain embedding the checkpoints before this option hold; "digits" holds
    sum(levels) + 1 (mask) rows. Both models run a loss with either."""
    for kind, rows in (("table", {"embedding": (13, 32)}), ("digits", {"digits": (7, 32)})):
        cfg = nav_config.preset("tiny", vocab_size=12, levels=_LEVELS, token_embed=kind)
        params = NavWorldModel(cfg).init(jax.random.key(0))
        shapes = jax.tree.map(lambda x: x.shape, params["token_embed"])
        assert {k: shapes[k] for k in rows} == rows
        assert ("extra" in shapes) == (kind == "digits")
    mcfg = manip_config.preset("tiny")
    for kind in ("table", "digits"):
        cfg = dataclasses.replace(mcfg, vocab_size=12, levels=_LEVELS, token_embed=kind)
        model = ManipWorldModel(cfg)
        params = model.init(jax.random.key(0))
        assert set(params["token_embed"]) == (
            {"embedding"} if kind == "table" else {"digits", "extra"}
        )


def test_a_digit_readout_carries_over_to_unseen_codes():
    """Target: channel 0's digit (of levels (8, 8)), channel 1 a nuisance. Trained on the 32
    codes with an even digit sum, scored on the 32 odd ones, which no training step touched:
    every digit value of each channel is seen, its combinations with the other channel's are
    not (as a new scene combines familiar parts). A table's unseen rows stay at their random
    init; the digits' rows are shared (measured on CPU: R² 0.975 against -2.36)."""
    levels, vocab = (8, 8), 64
    ids = np.arange(vocab)
    d0, d1 = ids % 8, ids // 8
    seen, unseen = ids[(d0 + d1) % 2 == 0], ids[(d0 + d1) % 2 == 1]
    target = d0 / 7.0  # f32 [V] in [0, 1]

    def fit(kind: str) -> float:
        embed = token_embedding(kind, vocab, 16, levels=levels)
        head = jax.random.normal(jax.random.key(1), (16,)) * 0.1
        params = {"embed": embed.init(jax.random.key(0), ids)["params"], "head": head}

        def predict(p, x):
            return embed.apply({"params": p["embed"]}, x) @ p["head"]

        def loss(p):
            return jnp.mean((predict(p, seen) - target[seen]) ** 2)

        tx = optax.adam(3e-2)
        opt = tx.init(params)

        @jax.jit
        def step(p, opt):
            g = jax.grad(loss)(p)
            updates, opt = tx.update(g, opt, p)
            return optax.apply_updates(p, updates), opt

        for _ in range(300):
            params, opt = step(params, opt)
        assert float(loss(params)) < 1e-3, kind  # both fit the codes they see
        pred = np.asarray(predict(params, unseen))
        truth = target[unseen]
        return 1.0 - np.sum((pred - truth) ** 2) / np.sum((truth - truth.mean()) ** 2)

    r2_digits, r2_table = fit("digits"), fit("table")
    assert r2_digits > 0.95 and r2_table < 0.3, (r2_digits, r2_table)
