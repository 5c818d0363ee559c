"""The documentation site builds in mkdocs' strict mode (every link and anchor resolves, every
docstring parses), with the API reference generated from the docstrings, the docs pages and the
notebooks. The notebooks are rendered without executing them here (NETPBC_DOCS_EXECUTE=false,
to stay fast); the README's command executes them."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_site_builds_strict(tmp_path):
    env = dict(os.environ, NETPBC_DOCS_EXECUTE="false", NO_MKDOCS_2_WARNING="1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    site = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"), "-d", str(site)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    assert not re.search(r"^WARNING", r.stderr, re.M), r.stderr[-4000:]
    # the docs pages, the README as home page, the notebooks
    for page in ("THEORY", "ARCHITECTURE", "EXTENDING", "TUNING", "SWEEPS"):
        assert (site / page / "index.html").stat().st_size > 10_000, page
    home = (site / "index.html").read_text()
    assert "Fifteen lines" in home and 'href="THEORY/#tight-rates-per-agent-and-per-edge"' in home
    nbs = sorted(p.stem for p in (ROOT / "notebooks").glob("*.ipynb"))
    for nb in nbs:
        html = (site / "notebooks" / nb / "index.html").read_text()
        assert "jp-Notebook" in html or "jupyter-wrapper" in html, nb
        assert "../docs/THEORY.md" not in html  # links between pages are links of the site
    # the API reference comes from the docstrings
    api = (site / "api" / "core" / "index.html").read_text()
    assert "Simulate the closed loop from a batch of initial conditions in one jitted call." in api
    io_page = (site / "api" / "io" / "index.html").read_text()
    for name in ("save_sweep", "write_npz", "ResultFormatError", "rerun"):
        assert name in io_page, name
    assert "def " not in (site / "api" / "controllers" / "index.html").read_text()[:200]
