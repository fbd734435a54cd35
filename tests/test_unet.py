"""TemporalUNet: exact parameter counts of the reference architecture, layers against their definitions, bad shapes."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.diffusion.unet import (ChannelLayerNorm, Conv1d, GroupNorm, LinearAttention, TemporalUNet,
                                      Upsample1d, sinusoidal_embedding)


def param_shapes(model, *inputs):
    return jax.eval_shape(model.init, jax.random.PRNGKey(0), *inputs)


def random_params(shapes, seed=0, scale=0.3):
    """Params of the given shapes with N(0, scale^2) entries (numpy: no RNG compile)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: (scale * rng.normal(size=s.shape)).astype(np.float32), shapes)


def n_params(model, batch=2):
    x = jnp.zeros((batch, model.horizon, model.transition_dim))
    shapes = param_shapes(model, x, jnp.zeros((batch,), jnp.int32))
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(shapes))


@pytest.mark.parametrize("kwargs, expected", [
    (dict(horizon=8, transition_dim=14), 3_956_302),                                    # hopper (spec §2.1)
    (dict(horizon=4, transition_dim=23, dim_mults=(1, 4, 8)), 3_685_943),               # cheetah
    (dict(horizon=4, transition_dim=23, dim_mults=(1, 4, 8), attention=True), 4_114_423),
    (dict(horizon=32, transition_dim=14, dim_mults=(1,)), 57_582),                      # shipped trainers
])
def test_parameter_count_matches_reference(kwargs, expected):
    assert n_params(TemporalUNet(**kwargs)) == expected


def test_output_shape_is_input_shape():
    model = TemporalUNet(horizon=8, transition_dim=14)
    out = jax.eval_shape(lambda x, t: model.init_with_output(jax.random.PRNGKey(0), x, t)[0],
                         jnp.zeros((3, 8, 14)), jnp.zeros((3,), jnp.int32))
    assert out.shape == (3, 8, 14)


@pytest.mark.parametrize("horizon, dim_mults", [(6, (1, 2, 4, 8)), (4, (1, 2, 2, 2)), (3, (1, 2))])
def test_horizon_not_divisible_raises_at_construction(horizon, dim_mults):
    with pytest.raises(ValueError, match="divisible"):
        TemporalUNet(horizon=horizon, transition_dim=14, dim_mults=dim_mults)


@pytest.mark.parametrize("kwargs, match", [
    (dict(dim=12), "divisible by 8"),
    (dict(kernel_size=4), "odd"),
    (dict(dim_mults=()), "dim_mults"),
    (dict(conv="fft"), "conv"),
    (dict(transition_dim=0), "transition_dim"),
])
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TemporalUNet(**{"horizon": 8, "transition_dim": 14, **kwargs})


def test_wrong_input_shape_raises():
    model = TemporalUNet(horizon=8, transition_dim=14)
    with pytest.raises(ValueError, match=r"\[B, 8, 14\]"):
        jax.eval_shape(model.init, jax.random.PRNGKey(0), jnp.zeros((2, 8, 13)), jnp.zeros((2,), jnp.int32))


def _torch_conv1d(x, w, b, stride, pad):
    """Direct loop definition of PyTorch Conv1d (cross-correlation), w [k, Ci, Co]."""
    length, k = x.shape[1], w.shape[0]
    out_len = (length + 2 * pad - k) // stride + 1
    xp = np.pad(x, ((0, 0), (pad, pad), (0, 0)))
    return np.stack([sum(xp[:, o * stride + m] @ w[m] for m in range(k)) for o in range(out_len)], 1) + b


def _torch_conv_transpose1d(x, w, b, stride=2, pad=1):
    """Direct scatter definition of PyTorch ConvTranspose1d: y[i*stride + m - pad] += x[i] @ w[m]."""
    bsz, length, _ = x.shape
    k = w.shape[0]
    out_len = (length - 1) * stride - 2 * pad + k
    y = np.zeros((bsz, out_len, w.shape[2]))
    for i in range(length):
        for m in range(k):
            o = i * stride + m - pad
            if 0 <= o < out_len:
                y[:, o] += x[:, i] @ w[m]
    return y + b


@pytest.mark.parametrize("conv", ["einsum", "lax"])
@pytest.mark.parametrize("length, kernel_size, stride", [(8, 5, 1), (2, 5, 1), (1, 5, 1), (8, 3, 2), (2, 3, 2),
                                                         (1, 3, 2)])
def test_conv1d_matches_pytorch_definition(conv, length, kernel_size, stride):
    layer = Conv1d(6, kernel_size, stride=stride, conv=conv)
    x = np.random.default_rng(0).normal(size=(2, length, 4)).astype(np.float32)
    params = random_params(param_shapes(layer, x))
    got = layer.apply(params, x)
    p = params["params"]
    want = _torch_conv1d(x, np.asarray(p["kernel"]), np.asarray(p["bias"]), stride, kernel_size // 2)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("conv", ["einsum", "lax"])
@pytest.mark.parametrize("length", [1, 4])
def test_upsample_matches_pytorch_conv_transpose(conv, length):
    layer = Upsample1d(5, conv=conv)
    x = np.random.default_rng(0).normal(size=(2, length, 3)).astype(np.float32)
    params = random_params(param_shapes(layer, x))
    got = layer.apply(params, x)
    p = params["params"]
    want = _torch_conv_transpose1d(x, np.asarray(p["kernel"]), np.asarray(p["bias"]))
    assert got.shape == (2, 2 * length, 5)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_einsum_and_lax_unets_agree_including_attention():
    kwargs = dict(horizon=2, transition_dim=5, dim=8, dim_mults=(1, 2), attention=True)  # lengths 2 -> 1
    fast, ref = TemporalUNet(**kwargs, conv="einsum"), TemporalUNet(**kwargs, conv="lax")
    x = np.random.default_rng(1).normal(size=(3, 2, 5)).astype(np.float32)
    t = jnp.array([0, 7, 99])
    params = random_params(param_shapes(fast, x, t))  # random norm scales and biases too: every term matters
    out_fast = jax.jit(fast.apply)(params, x, t)
    out_ref = jax.jit(ref.apply)(params, x, t)
    assert out_fast.shape == x.shape
    assert float(jnp.std(out_ref)) > 0.1
    np.testing.assert_allclose(out_fast, out_ref, rtol=1e-4, atol=1e-5)


def test_sinusoidal_embedding_formula():
    t = jnp.array([0, 3, 255])
    got = np.asarray(sinusoidal_embedding(t, 32))
    freqs = np.exp(-np.arange(16) * math.log(10000.0) / 15)
    want = np.concatenate([np.sin(np.outer([0, 3, 255], freqs)), np.cos(np.outer([0, 3, 255], freqs))], axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("offset", [0.0, 50.0])
def test_group_norm_matches_two_pass_definition(offset):
    """8 groups over (time, channels in group), eps 1e-5; one-pass variance stays accurate with a large mean."""
    x = (offset + np.random.default_rng(0).normal(size=(3, 4, 16))).astype(np.float32)
    params = random_params(param_shapes(GroupNorm(), x), seed=1)
    got = GroupNorm().apply(params, x)
    xg = x.astype(np.float64).reshape(3, 4, 8, 2)
    mean, var = xg.mean(axis=(1, 3), keepdims=True), xg.var(axis=(1, 3), keepdims=True)
    want = ((xg - mean) / np.sqrt(var + 1e-5)).reshape(3, 4, 16) * params["params"]["scale"] + params["params"]["bias"]
    np.testing.assert_allclose(got, want, atol=1e-5 if offset == 0 else 2e-3)


def test_linear_attention_with_prenorm_matches_definition():
    x = np.random.default_rng(0).normal(size=(2, 4, 8)).astype(np.float32)
    norm_p = random_params(param_shapes(ChannelLayerNorm(), x), seed=1)
    attn_p = random_params(param_shapes(LinearAttention(), x), seed=2)
    got = LinearAttention().apply(attn_p, ChannelLayerNorm().apply(norm_p, x))
    g, b = norm_p["params"]["g"], norm_p["params"]["b"]
    xn = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-5) * g + b
    p = attn_p["params"]
    qkv = xn @ p["Dense_0"]["kernel"]                                # [B, L, 3 * 4 heads * 32]
    q, k, v = (qkv[..., i * 128:(i + 1) * 128].reshape(2, 4, 4, 32) for i in range(3))
    q = q / np.sqrt(32)
    k = np.exp(k - k.max(1, keepdims=True))
    k = k / k.sum(1, keepdims=True)                                  # softmax over time
    out = np.einsum("bhde,bnhd->bnhe", np.einsum("bnhd,bnhe->bhde", k, v), q).reshape(2, 4, 128)
    want = out @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
