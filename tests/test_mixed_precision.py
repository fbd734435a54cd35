"""bfloat16 matmuls in the denoiser while sampling (`SamplerConfig.matmul_dtype`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.data.normalize import Normalizer
from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.sampler import SamplerConfig, sample_chunk_from_noise
from stitch_jax.diffusion.schedule import cosine_schedule
from stitch_jax.diffusion.train import TrainedDiffusion, make_model
from stitch_jax.diffusion.unet import Conv1d, TemporalUNet, Upsample1d, init_params, matmul
from conftest import unit_gaussian_score

S, A, T, D = 3, 1, 4, 8


def test_bfloat16_matmul_rounds_operands_and_accumulates_in_float32():
    x = jnp.array([[1.0 + 2.0**-10, 3.0]])  # 1 + 2^-10 is not a bfloat16 (8 mantissa bits): it rounds to 1
    w = jnp.array([[2.0], [1.0]])
    assert float(matmul(x, w)[0, 0]) == pytest.approx(2.0 + 2.0**-9 + 3.0, abs=0)
    got = matmul(x, w, "bfloat16")
    assert got.dtype == jnp.float32 and float(got[0, 0]) == 5.0
    # float32 accumulation: 512 products of 1/16 sum to 32; a bfloat16 accumulator stalls at 16, where its spacing
    # is 1/8 and 16 + 1/16 rounds back to 16
    x, w = jnp.ones((1, 512)), jnp.full((512, 1), 0.0625)
    assert float(matmul(x, w, "bfloat16")[0, 0]) == 32.0


def test_unet_in_bfloat16_keeps_parameters_and_stays_within_bfloat16_error():
    model = TemporalUNet(horizon=T, transition_dim=S + A, dim=8, dim_mults=(1, 2), attention=True)
    params = init_params(model, jax.random.PRNGKey(0))
    x = jax.random.normal(jax.random.PRNGKey(1), (6, T, S + A))
    t = jnp.array([0, 1, 2, 3, 5, 7])
    full = jax.jit(model.apply)(params, x, t)
    half = jax.jit(model.clone(compute_dtype="bfloat16").apply)(params, x, t)  # the same parameter tree
    assert half.dtype == jnp.float32
    rel = float(jnp.linalg.norm(half - full) / jnp.linalg.norm(full))
    assert 0.0 < rel < 0.03  # changed (bfloat16 is used) by a few bfloat16 ulps (2^-8 = 0.4 %) per layer


@pytest.mark.parametrize("layer", [Conv1d(6, 5), Conv1d(6, 3, stride=2), Upsample1d(6)],
                         ids=["conv_k5", "conv_stride2", "upsample"])
def test_lax_and_einsum_layers_round_alike_in_bfloat16(layer):
    x = jax.random.normal(jax.random.PRNGKey(5), (2, 8, 4))
    params = layer.init(jax.random.PRNGKey(6), x)
    out = {(conv, cd): jax.jit(layer.clone(conv=conv, compute_dtype=cd).apply)(params, x)
           for conv in ("einsum", "lax") for cd in ("float32", "bfloat16")}
    # the same bfloat16-rounded operands, float32 sums (in another order): the two paths agree far below the
    # bfloat16 rounding they both show against float32
    rounding = float(jnp.abs(out["lax", "bfloat16"] - out["lax", "float32"]).max())
    assert rounding > 1e-3
    np.testing.assert_allclose(out["lax", "bfloat16"], out["einsum", "bfloat16"], atol=1e-5)


def test_unknown_compute_dtype_is_refused():
    with pytest.raises(ValueError, match="compute_dtype"):
        TemporalUNet(horizon=T, transition_dim=S + A, dim_mults=(1, 2), compute_dtype="float16")
    with pytest.raises(ValueError, match="matmul_dtype"):
        SamplerConfig(matmul_dtype="fp8")


@pytest.fixture(scope="module")
def small_diffusion():
    config = DiffusionConfig(horizon=T, n_diffusion_steps=D, dim=8, dim_mults=(1, 2), steps=1)
    model = make_model(config, S + A)
    # scaled down: the default initialisation's random U-Net is chaotic over D steps (a bfloat16 ulp in step 1 grows
    # to 12 % of the sample by step D), which a trained denoiser is not; at 0.3 the sampler is stable like a trained one
    params = jax.tree.map(lambda p: 0.3 * p, init_params(model, jax.random.PRNGKey(2)))
    normalizer = Normalizer(jnp.array([0.5, -1.0, 0.0, 0.0]), jnp.array([2.0, 1.0, 0.5, 0.8]))
    return TrainedDiffusion(config=config, obs_dim=S, act_dim=A, params=params, schedule=cosine_schedule(D),
                            normalizer=normalizer)


def test_sampler_in_bfloat16_is_close_to_float32_and_float32_is_the_default(small_diffusion):
    cond = jax.random.normal(jax.random.PRNGKey(3), (5, S))
    noise = jax.random.normal(jax.random.PRNGKey(4), (D + 1, 5, T, S + A))
    score = unit_gaussian_score(0.3)
    guidance = GuidanceConfig.pendulum()

    def run(sampler):
        return jax.jit(lambda c, z: sample_chunk_from_noise(small_diffusion, c, z, score, None, guidance,
                                                            sampler=sampler))(cond, noise)

    default = run(SamplerConfig())
    np.testing.assert_array_equal(run(SamplerConfig(matmul_dtype="float32")), default)
    half = run(SamplerConfig(matmul_dtype="bfloat16"))
    np.testing.assert_array_equal(half[:, 0, :S], cond)  # conditioning is still exact
    rel = np.linalg.norm(np.asarray(half) - np.asarray(default)) / np.linalg.norm(np.asarray(default))
    assert 0.0 < rel < 1e-2  # measured 2e-4: bfloat16 is used, and its per-step error does not grow over D steps
    back = SamplerConfig.from_dict(SamplerConfig(matmul_dtype="bfloat16").to_dict())
    assert back.matmul_dtype == "bfloat16"
