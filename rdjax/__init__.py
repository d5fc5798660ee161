"""rdjax: neural-operator output-feedback boundary control of reaction-diffusion PDEs.

The numerical core (``rdjax.grid``, ``rdjax.kernels``, ``rdjax.numerics.simulate``) runs in float64;
import ``rdjax`` enables ``jax_enable_x64`` so that the numerics default to double precision.
The neural parts cast to float32 explicitly.

On the CPU, jaxlib 0.10.2 can deadlock (the process sleeps forever, intermittently) when one
jitted program runs two independent closed-loop scans side by side, as an evaluator holding a
reference and a controller run would.  rdjax's own programs run one scan each; on import,
rdjax also adds ``--xla_cpu_enable_concurrency_optimized_scheduler=false`` to XLA_FLAGS
(unless the user set that flag), which removed the hang in the reproducer at no measured cost.
Import rdjax before running any jax computation for the flag to take effect.

``import rdjax`` itself does not import jax: where jax is not imported yet it sets
``JAX_ENABLE_X64=1``, which jax reads when it is imported (so the command line can install
its signal handling before the two seconds of jax's import).
"""

import os
import sys

_FLAG = "xla_cpu_enable_concurrency_optimized_scheduler"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --{_FLAG}=false").strip()

if "jax" in sys.modules:
    sys.modules["jax"].config.update("jax_enable_x64", True)
else:
    os.environ["JAX_ENABLE_X64"] = "1"

__version__ = "0.1.0"
