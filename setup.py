"""Everything is declared in pyproject.toml; this only adds the committed models to a wheel.

A wheel holds the package only, and the blessed models live at ``pretrained/`` in the
repository (where the docs and tests name them).  ``build_py`` copies the index, its README
and every model the index lists into ``rdjax/pretrained`` of the build, where
``rdjax.models.checkpoint`` finds them when there is no source checkout.
"""

import json
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


class build_py_with_models(build_py):
    def run(self):
        super().run()
        src = ROOT / "pretrained"
        if not (src / "index.json").is_file():  # an sdist built without them
            return
        dst = Path(self.build_lib) / "rdjax" / "pretrained"
        shutil.rmtree(dst, ignore_errors=True)
        dst.mkdir(parents=True)
        for f in ("index.json", "README.md"):
            shutil.copy2(src / f, dst / f)
        for m in json.loads((src / "index.json").read_text())["models"]:
            shutil.copytree(src / m["name"], dst / m["name"])


setup(cmdclass={"build_py": build_py_with_models})
