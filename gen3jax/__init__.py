"""gen3jax: exact, differentiable, fast dynamics of the Kinova Gen3 7-DOF arm, and hand guiding.

Float64: nothing here switches it on at import. Call :func:`enable_float64` (or set
``JAX_ENABLE_X64=1``) before building a model; the CLI's ``verify`` command and the tests do.
"""

__version__ = "0.1.0"


def enable_float64() -> None:
    """Switch JAX to float64 (``jax_enable_x64``); call before creating arrays or models."""
    import jax

    jax.config.update("jax_enable_x64", True)
