"""Temporal U-Net denoiser (the Janner et al. Diffuser architecture), channels last: `[batch, T, C]`.

Structure (spec §2.1): sinusoidal step embedding -> MLP; per encoder level two residual temporal blocks
(Conv1d k -> GroupNorm(8) -> Mish, plus a per-block Linear of Mish(step embedding)), optional linear
attention, a skip, and a stride-2 downsample (not on the last level); a middle of two blocks; a decoder over all
levels but the first with concat(skip), two blocks, optional attention and a stride-2 transposed-conv upsample;
head Block(dim, dim) -> 1x1 conv. The first level's skip is unused, as in the reference.

Every convolution is written as one matmul over stacked shifted inputs (`conv="einsum"`, the default): the
model is tiny (T = 8), so training is launch-bound and a plain dot fuses better than a small convolution.
Taps that only ever see zero padding (kernel wider than the sequence, e.g. length 1 at the bottom of the U) are
skipped exactly. `conv="lax"` uses `lax.conv_general_dilated` with the same parameters, for comparison. For the
same reason the per-block step-embedding Linears are stored as one `time_proj` Linear (the blocks' kernels
concatenated in block order: encoder, middle, decoder), applied as one matmul.
"""

import contextlib
import contextvars
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from stitch_jax.checks import positive_int

CONV_IMPLS = ("einsum", "lax")
COMPUTE_DTYPES = ("float32", "bfloat16")
GROUPS = 8


def mish(x):
    """Mish activation x * tanh(softplus(x))."""
    return x * jnp.tanh(jax.nn.softplus(x))


class _UniformPool:
    """Hands out consecutive slices of one U(-1, 1) vector to the parameter initialisers (see `init_params`);
    with `values=None` it only counts the entries asked for."""

    def __init__(self, values=None):
        self.values, self.offset = values, 0

    def take(self, shape, dtype):
        n = math.prod(shape)
        self.offset += n
        if self.values is None:
            return jnp.zeros(shape, dtype)
        return self.values[self.offset - n:self.offset].reshape(shape).astype(dtype)


_POOL = contextvars.ContextVar("temporal_unet_init_pool", default=None)


@contextlib.contextmanager
def _using_pool(pool):
    token = _POOL.set(pool)
    try:
        yield pool
    finally:
        _POOL.reset(token)


def _uniform(bound):
    """U(-bound, bound) initialiser (PyTorch's default for conv and linear layers)."""
    def init(key, shape, dtype=jnp.float32):
        pool = _POOL.get()
        if pool is None:
            return jax.random.uniform(key, shape, dtype, -bound, bound)
        return bound * pool.take(shape, dtype)
    return init


def init_params(model, key, batch: int = 1):
    """Variables of `model` (same structure and distributions as `model.init`) with every random parameter cut
    from ONE uniform draw: a single RNG op instead of one per tensor, which compiles far faster on CPU."""
    x = jnp.zeros((batch, model.horizon, model.transition_dim), jnp.float32)
    t = jnp.zeros((batch,), jnp.int32)
    with _using_pool(_UniformPool()) as counter:
        jax.eval_shape(model.init, key, x, t)
    with _using_pool(_UniformPool(jax.random.uniform(key, (counter.offset,), jnp.float32, -1.0, 1.0))):
        return model.init(key, x, t)


def sinusoidal_embedding(t, dim):
    """`t [...]` (diffusion step, used unscaled) -> `[..., dim]` = [sin(t f_k), cos(t f_k)],
    f_k = 1e4^(-k/max(dim/2-1, 1)). Shared by the U-Net and the diffusion policy's action denoiser."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / max(half - 1, 1))
    angles = jnp.asarray(t, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def matmul(x, w, compute_dtype: str = "float32"):
    """`x [..., Ci] @ w [Ci, Co]`. "float32": the plain product (XLA's default precision). "bfloat16": both
    operands rounded to bfloat16, products accumulated and returned in float32 (mixed precision)."""
    if compute_dtype == "float32":
        return x @ w
    return jnp.matmul(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16), preferred_element_type=jnp.float32)


def lax_conv(x, kernel, compute_dtype: str = "float32", **conv_args):
    """`lax.conv_general_dilated(x [B,L,Ci], kernel [k,Ci,Co], **conv_args)` in NWC / WIO layout, with operands and
    accumulation as `matmul`'s for `compute_dtype`."""
    dimension_numbers = ("NWC", "WIO", "NWC")
    if compute_dtype == "float32":
        return lax.conv_general_dilated(x, kernel, dimension_numbers=dimension_numbers, **conv_args)
    return lax.conv_general_dilated(x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16),
                                    dimension_numbers=dimension_numbers, preferred_element_type=jnp.float32,
                                    **conv_args)


def _shifted_taps(x, kernel_size, stride):
    """Stack the inputs each output position sees: `x [B,L,Ci]` -> (`taps [B,L_out,k',Ci]`, lo, hi).

    "same" padding k//2 with the given stride (L_out = ceil(L/stride)). Taps whose every input is padding are
    dropped: `taps` holds kernel taps lo..hi-1 only (k' = hi - lo).
    """
    length = x.shape[1]
    pad = kernel_size // 2
    out_len = -(-length // stride)
    offsets = [j - pad for j in range(kernel_size)]
    used = [j for j, off in enumerate(offsets)
            if any(0 <= o * stride + off < length for o in range(out_len))]
    lo, hi = used[0], used[-1]
    left = max(0, -offsets[lo])
    right = max(0, (out_len - 1) * stride + offsets[hi] - (length - 1))
    xp = jnp.pad(x, ((0, 0), (left, right), (0, 0)))
    taps = [lax.slice_in_dim(xp, offsets[j] + left, offsets[j] + left + (out_len - 1) * stride + 1, stride, axis=1)
            for j in range(lo, hi + 1)]
    return jnp.stack(taps, axis=2), lo, hi + 1


class Conv1d(nn.Module):
    """Conv1d with "same" padding k//2 and optional stride 2 (output length ceil(L/stride)).

    `[B,L,Ci]` -> `[B,L_out,features]`; kernel `[k, Ci, features]`, PyTorch-style uniform init. `compute_dtype`:
    see `matmul`.
    """
    features: int
    kernel_size: int
    stride: int = 1
    use_bias: bool = True
    conv: str = "einsum"
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        cin = x.shape[-1]
        bound = 1.0 / math.sqrt(cin * self.kernel_size)
        kernel = self.param("kernel", _uniform(bound), (self.kernel_size, cin, self.features))
        if self.conv == "lax":
            pad = self.kernel_size // 2
            y = lax_conv(x, kernel, self.compute_dtype, window_strides=(self.stride,), padding=[(pad, pad)])
        elif self.kernel_size == 1 and self.stride == 1:
            y = matmul(x, kernel[0], self.compute_dtype)
        else:
            taps, lo, hi = _shifted_taps(x, self.kernel_size, self.stride)
            b, l_out, k, _ = taps.shape
            y = matmul(taps.reshape(b, l_out, k * cin), kernel[lo:hi].reshape(k * cin, self.features),
                       self.compute_dtype)
        if self.use_bias:
            y = y + self.param("bias", _uniform(bound), (self.features,))
        return y


class Upsample1d(nn.Module):
    """ConvTranspose1d(k=4, stride 2, padding 1) in PyTorch semantics: `[B,L,Ci]` -> `[B,2L,features]`.

    y[o] = sum over (i, m) with o = 2i + m - 1 of x[i] @ W[m]: even outputs use taps (1, 3) on x[j], x[j-1],
    odd outputs taps (0, 2) on x[j+1], x[j].
    """
    features: int
    conv: str = "einsum"
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        b, length, cin = x.shape
        bound = 1.0 / math.sqrt(self.features * 4)
        kernel = self.param("kernel", _uniform(bound), (4, cin, self.features))
        bias = self.param("bias", _uniform(bound), (self.features,))
        if self.conv == "lax":
            y = lax_conv(x, kernel[::-1], self.compute_dtype, window_strides=(1,), padding=[(2, 2)],
                         lhs_dilation=(2,))
            return y + bias
        xp = jnp.pad(x, ((0, 0), (1, 1), (0, 0)))
        prev, nxt = xp[:, :length], xp[:, 2:]
        even = matmul(jnp.concatenate([x, prev], -1), jnp.concatenate([kernel[1], kernel[3]], 0), self.compute_dtype)
        odd = matmul(jnp.concatenate([nxt, x], -1), jnp.concatenate([kernel[0], kernel[2]], 0), self.compute_dtype)
        y = jnp.stack([even, odd], axis=2).reshape(b, 2 * length, self.features)
        return y + bias


class GroupNorm(nn.Module):
    """GroupNorm(8 groups, eps 1e-5) over (time, channels-in-group) via a reshape: `[B,L,C]` -> `[B,L,C]`.

    Mean and mean square come from one pass (sibling reductions fuse into one kernel); var = E[x^2] - E[x]^2.
    """
    groups: int = GROUPS
    eps: float = 1e-5

    @nn.compact
    def __call__(self, x):
        b, length, c = x.shape
        xg = x.reshape(b, length, self.groups, c // self.groups)
        mean = xg.mean(axis=(1, 3), keepdims=True)
        var = jnp.maximum(jnp.square(xg).mean(axis=(1, 3), keepdims=True) - jnp.square(mean), 0.0)
        xn = ((xg - mean) * lax.rsqrt(var + self.eps)).reshape(b, length, c)
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        return xn * scale + bias


class Dense(nn.Module):
    """Linear layer with PyTorch-style uniform init: `[..., Ci]` -> `[..., features]`."""
    features: int
    use_bias: bool = True
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        bound = 1.0 / math.sqrt(x.shape[-1])
        y = matmul(x, self.param("kernel", _uniform(bound), (x.shape[-1], self.features)), self.compute_dtype)
        if self.use_bias:
            y = y + self.param("bias", _uniform(bound), (self.features,))
        return y


class Block(nn.Module):
    """Conv1d(k, same) -> GroupNorm(8) -> Mish: `[B,L,Ci]` -> `[B,L,features]`."""
    features: int
    kernel_size: int
    conv: str = "einsum"
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        x = Conv1d(self.features, self.kernel_size, conv=self.conv, compute_dtype=self.compute_dtype)(x)
        return mish(GroupNorm()(x))


class ResidualTemporalBlock(nn.Module):
    """h = Block(x) + tproj; h = Block(h); return h + R(x) (R = 1x1 conv if widths differ).

    `x [B,L,Ci]`, `tproj [B,features]` (this block's Linear(Mish(temb)), computed by the parent) -> `[B,L,features]`.
    """
    features: int
    kernel_size: int
    conv: str = "einsum"
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x, tproj):
        h = Block(self.features, self.kernel_size, self.conv, self.compute_dtype)(x) + tproj[:, None, :]
        h = Block(self.features, self.kernel_size, self.conv, self.compute_dtype)(h)
        residual = x if x.shape[-1] == self.features else Conv1d(
            self.features, 1, conv=self.conv, compute_dtype=self.compute_dtype)(x)
        return h + residual


class ChannelLayerNorm(nn.Module):
    """LayerNorm over channels at each time step (eps 1e-5, learnable g and b): `[B,L,C]` -> `[B,L,C]`."""
    eps: float = 1e-5

    @nn.compact
    def __call__(self, x):
        mean = x.mean(-1, keepdims=True)
        var = jnp.square(x - mean).mean(-1, keepdims=True)
        g = self.param("g", nn.initializers.ones, (x.shape[-1],))
        b = self.param("b", nn.initializers.zeros, (x.shape[-1],))
        return (x - mean) * lax.rsqrt(var + self.eps) * g + b


class LinearAttention(nn.Module):
    """Linear attention, 4 heads of 32: softmax(k) over time, context = k^T v, out = context^T q (q * 32^-0.5).

    `[B,L,C]` -> `[B,L,C]`; qkv by a bias-free 1x1 conv, output by a 1x1 conv.
    """
    heads: int = 4
    dim_head: int = 32
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        b, length, c = x.shape
        qkv = Dense(3 * self.heads * self.dim_head, use_bias=False, compute_dtype=self.compute_dtype)(x)
        q, k, v = jnp.split(qkv.reshape(b, length, 3, self.heads, self.dim_head), 3, axis=2)
        q, k, v = q[:, :, 0], k[:, :, 0], v[:, :, 0]
        q = q * self.dim_head ** -0.5
        k = jax.nn.softmax(k, axis=1)
        context = jnp.einsum("bnhd,bnhe->bhde", k, v)
        out = jnp.einsum("bhde,bnhd->bnhe", context, q).reshape(b, length, self.heads * self.dim_head)
        return Dense(c, compute_dtype=self.compute_dtype)(out)


class TemporalUNet(nn.Module):
    """Diffuser temporal U-Net. `apply(params, x [B,T,C], t [B] int) -> [B,T,C]` (epsilon or x0 prediction).

    `compute_dtype` ("float32" default, or "bfloat16") is the operand type of every matmul (`matmul`); it does not
    change the parameters (float32, the same tree either way), so a float32-trained model can sample in bfloat16.

    `horizon` must be divisible by 2^(len(dim_mults)-1) and `dim * m` by 8 for every multiplier (GroupNorm(8)).
    With C = 14, T = 8 and the defaults it has 3,956,302 parameters.
    """
    horizon: int
    transition_dim: int
    dim: int = 32
    dim_mults: tuple = (1, 2, 4, 8)
    kernel_size: int = 5
    attention: bool = False
    conv: str = "einsum"
    compute_dtype: str = "float32"

    def __post_init__(self):
        if isinstance(self.dim_mults, list):
            object.__setattr__(self, "dim_mults", tuple(self.dim_mults))
        validate_unet_args(self.horizon, self.transition_dim, self.dim, self.dim_mults, self.kernel_size,
                           self.conv, self.compute_dtype)
        super().__post_init__()

    @nn.compact
    def __call__(self, x, t):
        if x.ndim != 3 or x.shape[1:] != (self.horizon, self.transition_dim):
            raise ValueError(f"TemporalUNet expects x of shape [B, {self.horizon}, {self.transition_dim}], "
                             f"got {x.shape}")
        if t.shape != (x.shape[0],):
            raise ValueError(f"TemporalUNet expects t of shape [{x.shape[0]}], got {t.shape}")
        k, conv, cd = self.kernel_size, self.conv, self.compute_dtype
        temb = sinusoidal_embedding(t, self.dim)
        temb = Dense(self.dim, compute_dtype=cd)(mish(Dense(4 * self.dim, compute_dtype=cd)(temb)))

        dims = [self.transition_dim] + [self.dim * m for m in self.dim_mults]
        levels = list(zip(dims[:-1], dims[1:]))
        widths = ([d for _, d_out in levels for d in (d_out, d_out)] + [dims[-1]] * 2
                  + [d for d_in, _ in reversed(levels[1:]) for d in (d_in, d_in)])
        # every block's Linear(32 -> width) of Mish(temb) in one matmul (same parameters, one kernel)
        tproj = Dense(sum(widths), name="time_proj", compute_dtype=cd)(mish(temb))
        tproj = iter(jnp.split(tproj, np.cumsum(widths)[:-1], axis=-1))

        h, skips = x, []
        for i, (_, d_out) in enumerate(levels):
            h = ResidualTemporalBlock(d_out, k, conv, cd)(h, next(tproj))
            h = ResidualTemporalBlock(d_out, k, conv, cd)(h, next(tproj))
            h = self._maybe_attention(h)
            skips.append(h)
            if i < len(levels) - 1:
                h = Conv1d(d_out, 3, stride=2, conv=conv, compute_dtype=cd)(h)

        h = ResidualTemporalBlock(dims[-1], k, conv, cd)(h, next(tproj))
        h = self._maybe_attention(h)
        h = ResidualTemporalBlock(dims[-1], k, conv, cd)(h, next(tproj))

        for d_in, _ in reversed(levels[1:]):
            h = jnp.concatenate([h, skips.pop()], axis=-1)
            h = ResidualTemporalBlock(d_in, k, conv, cd)(h, next(tproj))
            h = ResidualTemporalBlock(d_in, k, conv, cd)(h, next(tproj))
            h = self._maybe_attention(h)
            h = Upsample1d(d_in, conv, cd)(h)

        h = Block(self.dim, k, conv, cd)(h)
        return Conv1d(self.transition_dim, 1, conv=conv, compute_dtype=cd)(h)

    def _maybe_attention(self, h):
        if not self.attention:
            return h
        return h + LinearAttention(compute_dtype=self.compute_dtype)(ChannelLayerNorm()(h))


def validate_unet_args(horizon, transition_dim, dim, dim_mults, kernel_size, conv="einsum", compute_dtype="float32"):
    """Raise ValueError naming the first invalid U-Net argument."""
    for name, value in (("horizon", horizon), ("transition_dim", transition_dim), ("dim", dim),
                        ("kernel_size", kernel_size)):
        positive_int(value, f"TemporalUNet: {name}")
    if not isinstance(dim_mults, tuple) or not dim_mults or any(
            isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1 for m in dim_mults):
        raise ValueError(f"TemporalUNet: dim_mults must be a non-empty tuple of positive ints, got {dim_mults!r}")
    if kernel_size % 2 == 0:
        raise ValueError(f"TemporalUNet: kernel_size must be odd for 'same' padding, got {kernel_size}")
    bad = [dim * m for m in dim_mults if (dim * m) % GROUPS]
    if bad:
        raise ValueError(f"TemporalUNet: every width dim*m must be divisible by {GROUPS} (GroupNorm), got {bad}")
    factor = 2 ** (len(dim_mults) - 1)
    if horizon % factor:
        raise ValueError(f"TemporalUNet: horizon {horizon} must be divisible by 2^(len(dim_mults)-1) = {factor} "
                         f"for dim_mults={dim_mults}")
    if conv not in CONV_IMPLS:
        raise ValueError(f"TemporalUNet: conv must be one of {CONV_IMPLS}, got {conv!r}")
    if compute_dtype not in COMPUTE_DTYPES:
        raise ValueError(f"TemporalUNet: compute_dtype must be one of {COMPUTE_DTYPES}, got {compute_dtype!r}")
