"""dail_jax: Transformer-based deep imitation learning for dual-arm manipulation in JAX/MJX.

Importing the package has no side effects; an entry point calls ``dail_jax.runtime.setup()``
(XLA flags, compile cache, third-party noise) before its first JAX computation.
"""

__version__ = "0.1.0"
