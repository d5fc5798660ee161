"""rdjax: neural-operator output-feedback boundary control of reaction-diffusion PDEs.

The numerical core (``rdjax.grid``, ``rdjax.kernels``, ``rdjax.simulate``) runs in float64;
import ``rdjax`` enables ``jax_enable_x64`` so that the numerics default to double precision.
The neural parts cast to float32 explicitly.
"""

import jax

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
