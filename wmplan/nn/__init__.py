"""Shared neural-network building blocks (Flax linen); see `wmplan.nn.layers`."""

from wmplan.nn.layers import (
    AdaLNModulation,
    Attention,
    CrossAttentionBlock,
    Mlp,
    MMDiTBlock,
    TimestepEmbedder,
    TransformerBlock,
    dot_product_attention,
    modulate,
    patchify,
    sincos_1d_pos_embed,
    sincos_2d_pos_embed,
    timestep_embedding,
    unpatchify,
)

__all__ = [
    "AdaLNModulation",
    "Attention",
    "CrossAttentionBlock",
    "MMDiTBlock",
    "Mlp",
    "TimestepEmbedder",
    "TransformerBlock",
    "dot_product_attention",
    "modulate",
    "patchify",
    "sincos_1d_pos_embed",
    "sincos_2d_pos_embed",
    "timestep_embedding",
    "unpatchify",
]
