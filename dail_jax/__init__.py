"""dail_jax: Transformer-based deep imitation learning for dual-arm manipulation in JAX/MJX."""

__version__ = "0.1.0"
