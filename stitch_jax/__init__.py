"""stitch_jax: off-policy evaluation by guided diffusion with trajectory stitching (STITCH-OPE) in JAX."""

__version__ = "0.1.0"
