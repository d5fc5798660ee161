"""The README's front-page example runs as written, from the repository root."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_readme_python_example_runs_as_written(tmp_path):
    """The README's Python block, run as a new user would: it loads the blessed DeepONet-LTI,
    prints the committed Table 1 cell at nu = 6.5 and writes a plot."""
    if not (ROOT / "pretrained" / "paper-05ms-lti-floor-finetuned").exists():
        pytest.skip("pretrained/paper-05ms-lti-floor-finetuned is not in this checkout")
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## In Python\n\n```python\n(.*?)```", readme, re.S).group(1)
    code = block.replace('plt.savefig("closed_loop.png")', f'plt.savefig("{tmp_path}/c.png")')
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "norm u(T): network 5.61e-08, backstepping 9.62e-08" in r.stdout
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"


def test_readme_points_only_inside_the_repository():
    """Every relative link of the README resolves to a file of this repository."""
    readme = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(([^)#]+)\)", readme)
    assert links
    for link in links:
        assert (ROOT / link).exists(), link
    assert "../" not in readme
