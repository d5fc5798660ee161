import jax

import rdjax  # noqa: F401  (sets XLA_FLAGS before any jax backend starts)

jax.config.update("jax_enable_x64", True)
