"""ViT image encoders for CompACT's E_compact, and loading pretrained weights from a local file.

CompACT (Sec. E) encodes images with a frozen DINOv3 ViT-B and re-initialises the affine
parameters of that ViT's last LayerNorm (weight 1, bias 0): with the pretrained affine the
features have statistics that made the FSQ codebook collapse. This module provides

* `ViTConfig` / `ViT`: a plain pre-LN ViT (Dosovitskiy et al. 2021) over non-overlapping
  patches: conv patch embedding, learned position embedding, `depth` transformer blocks, final
  LayerNorm (`final_norm`). No class or register tokens: the latent resampler reads the patch
  features only. From scratch by default.
* `load_pretrained_vit(path, config)`: reads a ViT of the same config from a local ``.npz``
  (flat, keys ``"block_0/attn/query/kernel"``) or ``.msgpack`` (flax.serialization of the
  nested dict) file into the params tree, checking every name and shape, and re-initialises
  `final_norm` as the paper does. Converting real DINOv3 (PyTorch) weights to this layout is a
  separate one-off script; this loader deliberately accepts only exact matches.
* ``frozen=True``: `jax.lax.stop_gradient` on the output of the transformer blocks, i.e. the
  backbone features are frozen but the re-initialised final LayerNorm after them stays
  trainable (the paper re-initialises it precisely so that it can adapt). Note that
  stop_gradient only zeroes gradients: AdamW's decoupled weight decay would still shrink frozen
  weights, so the optimizer must also mask them (`CompactTokenizer.trainable_mask`).

Images enter as f32 [B, H, W, 3] in [0, 1] and are normalised with the ImageNet mean/std that
DINO-family backbones expect.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from wmplan.nn.layers import TransformerBlock

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """ViT encoder hyperparameters.

    Attributes:
      image_size: H = W of the input images; must be divisible by `patch_size`.
      patch_size: p; the encoder returns (H/p)^2 patch features.
      dim, depth, num_heads, mlp_dim: width, number of blocks, heads, MLP hidden width.
      frozen: stop gradients through the patch embedding and blocks (see module docstring).
      dtype: compute dtype, "float32" or "bfloat16" (parameters are always float32).
    """

    image_size: int = 64
    patch_size: int = 8
    dim: int = 256
    depth: int = 6
    num_heads: int = 4
    mlp_dim: int = 1024
    frozen: bool = False
    dtype: str = "float32"

    def __post_init__(self):
        for name in ("image_size", "patch_size", "dim", "depth", "num_heads", "mlp_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ViTConfig.{name} must be a positive int; got {value!r}")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"ViTConfig.image_size={self.image_size} must be divisible by "
                f"patch_size={self.patch_size}"
            )
        if self.dim % self.num_heads:
            raise ValueError(f"ViTConfig.dim={self.dim} must be divisible by {self.num_heads}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"ViTConfig.dtype must be one of {_DTYPES}; got {self.dtype!r}")

    @property
    def num_patches(self) -> int:
        """P = (image_size / patch_size)^2."""
        return (self.image_size // self.patch_size) ** 2


class ViT(nn.Module):
    """ViT over non-overlapping patches: f32 [B, H, W, 3] in [0, 1] -> f32/bf16 [B, P, dim].

    Use `vit_from_config` to build one; attributes mirror `ViTConfig` (minus image_size, which
    the input fixes).
    """

    patch_size: int
    dim: int
    depth: int
    num_heads: int
    mlp_dim: int
    frozen: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        x = (images - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
        p = self.patch_size
        x = nn.Conv(
            self.dim,
            (p, p),
            strides=(p, p),
            padding="VALID",
            dtype=self.dtype,
            name="patch_embed",
        )(x.astype(self.dtype))
        b, gh, gw, _ = x.shape
        x = x.reshape(b, gh * gw, self.dim)
        pos = self.param(
            "pos_embed", nn.initializers.normal(stddev=0.02), (1, gh * gw, self.dim), jnp.float32
        )
        x = x + pos.astype(self.dtype)
        for i in range(self.depth):
            x = TransformerBlock(self.num_heads, self.mlp_dim, dtype=self.dtype, name=f"block_{i}")(
                x
            )
        if self.frozen:
            x = jax.lax.stop_gradient(x)
        return nn.LayerNorm(dtype=self.dtype, name="final_norm")(x)


def vit_from_config(config: ViTConfig, name: str | None = None) -> ViT:
    """The `ViT` module described by `config`."""
    return ViT(
        patch_size=config.patch_size,
        dim=config.dim,
        depth=config.depth,
        num_heads=config.num_heads,
        mlp_dim=config.mlp_dim,
        frozen=config.frozen,
        dtype=jnp.dtype(config.dtype),
        name=name,
    )


def vit_param_shapes(config: ViTConfig) -> dict[str, tuple[int, ...]]:
    """Flat ``{"block_0/attn/query/kernel": shape, ...}`` of a ViT with `config` (no allocation)."""
    dummy = jax.ShapeDtypeStruct((1, config.image_size, config.image_size, 3), jnp.float32)
    shapes = jax.eval_shape(vit_from_config(config).init, jax.random.key(0), dummy)["params"]
    return {k: tuple(v.shape) for k, v in _flatten(shapes).items()}


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in tree.items():
        path = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, dict) or hasattr(value, "items"):
            out.update(_flatten(value, path))
        else:
            out[path] = value
    return out


def _unflatten(flat: dict[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for path, value in flat.items():
        node = tree
        *parents, leaf = path.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def save_vit_params(path: str | os.PathLike, params: dict[str, Any]) -> None:
    """Writes a ViT params tree to ``.npz`` (flat '/' keys) or ``.msgpack`` (nested)."""
    path = Path(path)
    host = jax.tree.map(np.asarray, params)
    if path.suffix == ".npz":
        np.savez(path, **_flatten(host))
    elif path.suffix == ".msgpack":
        path.write_bytes(flax.serialization.msgpack_serialize(host))
    else:
        raise ValueError(f"path must end in .npz or .msgpack; got {str(path)!r}")


def load_pretrained_vit(
    path: str | os.PathLike, config: ViTConfig, *, reinit_final_norm: bool = True
) -> dict[str, Any]:
    """Loads the params of a ViT with `config` from a local file, checking every parameter.

    Args:
      path: ``.npz`` with flat '/'-joined keys, or ``.msgpack`` with the nested dict (either
        may be wrapped in a top-level ``"params"`` entry).
      config: the ViT's config; names and shapes must match it exactly.
      reinit_final_norm: set ``final_norm`` scale to 1 and bias to 0 (CompACT Sec. E).

    Returns:
      the ViT params tree (nested dict of f32 jax arrays), as `ViT.init(...)["params"]`.

    Raises:
      FileNotFoundError: `path` does not exist.
      ValueError: unknown suffix; a parameter the config needs is missing from the file; the
        file holds a parameter the config does not have; or a shape differs (the message
        names the parameter and both shapes).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained ViT weights not found: {str(path)!r} is not a file")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as f:
            flat = {k: np.asarray(f[k]) for k in f.files}
    elif path.suffix == ".msgpack":
        flat = _flatten(flax.serialization.msgpack_restore(path.read_bytes()))
    else:
        raise ValueError(f"pretrained ViT file must end in .npz or .msgpack; got {str(path)!r}")
    if flat and all(k.startswith("params/") for k in flat):
        flat = {k[len("params/") :]: v for k, v in flat.items()}

    expected = vit_param_shapes(config)
    missing = sorted(set(expected) - set(flat))
    if missing:
        raise ValueError(
            f"pretrained ViT {str(path)!r} is missing parameter {missing[0]!r} (expected shape "
            f"{expected[missing[0]]}; {len(missing)} missing in all) for {config}"
        )
    unexpected = sorted(set(flat) - set(expected))
    if unexpected:
        raise ValueError(
            f"pretrained ViT {str(path)!r} has parameter {unexpected[0]!r} that a ViT with "
            f"{config} does not have ({len(unexpected)} unexpected in all)"
        )
    for name, shape in expected.items():
        if tuple(flat[name].shape) != shape:
            raise ValueError(
                f"pretrained ViT {str(path)!r}: parameter {name!r} has shape "
                f"{tuple(flat[name].shape)}, but {config} expects {shape}"
            )
    params = _unflatten({k: jnp.asarray(v, jnp.float32) for k, v in flat.items()})
    if reinit_final_norm:
        norm = params["final_norm"]
        params["final_norm"] = {
            "scale": jnp.ones_like(norm["scale"]),
            "bias": jnp.zeros_like(norm["bias"]),
        }
    return params
