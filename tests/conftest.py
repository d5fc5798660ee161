import jax
import pytest

import rdjax  # noqa: F401  (sets XLA_FLAGS before any jax backend starts)

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """The tiny preset's data set (seed 0), made once per session and shared by the tests of
    every layer that read data: (workdir, make_dataset's summary).  Copy it before changing
    anything in it."""
    from rdjax.config import get_config
    from rdjax.data.generate import make_dataset

    wd = tmp_path_factory.mktemp("tiny-data")
    return wd, make_dataset(get_config("tiny"), seed=0, workdir=wd)
