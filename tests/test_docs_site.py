"""The documentation site builds in mkdocs' strict mode (every link and anchor resolves, every
docstring parses), with the API reference generated from the docstrings, the docs pages and the
notebooks. The notebooks are rendered without executing them here (NETPBC_DOCS_EXECUTE=false,
to stay fast); the README's command executes them.

The built HTML is parsed (one build per module): every notebook is in the navigation, the maths
of docs/THEORY.md is marked for MathJax (pymdownx.arithmatex), the API reference shows no raw
Sphinx role (``:meth:``) and no attribute row split into a name and a bogus type ("tail," /
"head"), and the stylesheet that keeps notebook cells inside the page is linked.
"""

import os
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted(p.stem for p in (ROOT / "notebooks").glob("*.ipynb"))
API_PAGES = sorted(p.stem for p in (ROOT / "docs" / "api").glob("*.md") if p.stem != "index")


class _Text(HTMLParser):
    """The visible text of a page (scripts and styles left out) and every ``href``."""

    def __init__(self):
        super().__init__()
        self.text, self.hrefs, self._skip = [], [], 0

    def handle_starttag(self, tag, attrs):
        self._skip += tag in ("script", "style")
        self.hrefs += [v for k, v in attrs if k == "href" and v]

    def handle_endtag(self, tag):
        self._skip -= tag in ("script", "style") and self._skip > 0

    def handle_data(self, data):
        if not self._skip:
            self.text.append(data)


def _parse(path: Path) -> _Text:
    p = _Text()
    p.feed(path.read_text())
    return p


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    env = dict(os.environ, NETPBC_DOCS_EXECUTE="false", NO_MKDOCS_2_WARNING="1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    site = tmp_path_factory.mktemp("docs") / "site"
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"), "-d", str(site)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    assert not re.search(r"^WARNING", r.stderr, re.M), r.stderr[-4000:]
    return site


@pytest.mark.slow
def test_site_builds_strict(site):
    # the docs pages, the README as home page, the notebooks
    for page in ("THEORY", "ARCHITECTURE", "EXTENDING", "TUNING", "SWEEPS"):
        assert (site / page / "index.html").stat().st_size > 10_000, page
    home = (site / "index.html").read_text()
    assert "Fifteen lines" in home and 'href="THEORY/#tight-rates-per-agent-and-per-edge"' in home
    for nb in NOTEBOOKS:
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


def test_every_notebook_is_in_the_navigation(site):
    """The navigation of every page lists every notebook of notebooks/ (05 was built but unlisted)."""
    assert len(NOTEBOOKS) >= 5
    for page in ("index.html", "THEORY/index.html", "api/core/index.html"):
        hrefs = set(_parse(site / page).hrefs)
        prefix = "" if page == "index.html" else "../" * page.count("/")
        missing = [nb for nb in NOTEBOOKS if f"{prefix}notebooks/{nb}/" not in hrefs]
        assert not missing, f"{page}: notebooks missing from the navigation: {missing}"


def test_a_notebook_missing_from_mkdocs_yml_is_appended_to_the_navigation():
    """docs/_hooks.py's on_config: a notebook that mkdocs.yml's nav does not list (a new one) is added."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_netpbc_docs_hooks", ROOT / "docs" / "_hooks.py")
    hooks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hooks)
    nav = [{"Home": "index.md"}, {"Notebooks": [f"notebooks/{NOTEBOOKS[0]}.ipynb", {"Named": f"notebooks/{NOTEBOOKS[1]}.ipynb"}]}]
    hooks.on_config({"nav": nav})
    assert nav[1]["Notebooks"][:2] == [f"notebooks/{NOTEBOOKS[0]}.ipynb", {"Named": f"notebooks/{NOTEBOOKS[1]}.ipynb"}]
    assert nav[1]["Notebooks"][2:] == [f"notebooks/{nb}.ipynb" for nb in NOTEBOOKS[2:]]
    assert nav[0] == {"Home": "index.md"}


def test_theory_maths_is_rendered_by_mathjax(site):
    html = (site / "THEORY" / "index.html").read_text()
    blocks = re.findall(r'<div class="arithmatex">\\\[(.*?)\\\]</div>', html, re.S)
    assert len(blocks) >= 10, "display equations of THEORY.md are not marked for MathJax"
    assert any(r"\beta^*" in b for b in blocks) and any(r"\frac{dS}{dt}" in b for b in blocks)
    assert "$$" not in "".join(_parse(site / "THEORY" / "index.html").text)  # none left as text
    scripts = re.findall(r'<script src="([^"]+)"', html)
    assert any(s.endswith("javascripts/mathjax.js") for s in scripts), scripts
    assert any("mathjax@3" in s for s in scripts), scripts
    assert (site / "javascripts" / "mathjax.js").read_text().count("arithmatex") >= 1


@pytest.mark.parametrize("page", API_PAGES)
def test_api_page_is_clean(site, page):
    """No raw Sphinx role in the text, no attribute or parameter row whose name ends in a comma
    (Griffe reads ``tail, head: ...`` in an Attributes section as the name ``tail,`` of type ``head``)."""
    path = site / "api" / page / "index.html"
    html = path.read_text()
    text = "".join(_parse(path).text)
    roles = re.findall(r".{0,40}:(?:py:)?(?:meth|func|class|attr|mod|data|exc|obj|const):.{0,40}", text)
    assert not roles, f"raw roles on api/{page}: {roles[:5]}"
    split = re.findall(r'<td><code>(?:<span title="[^"]*">)?([^<]*,)\s*(?:</span>)?</code></td>', html)
    assert not split, f"rows of api/{page} split into a name and a type: {split}"


def test_roles_become_cross_references(site):
    """``:class:`~netpbc.Network``` and friends become links where mkdocstrings documents the object."""
    html = (site / "api" / "core" / "index.html").read_text()
    assert re.search(r'<a class="autorefs autorefs-internal"[^>]*href="[^"]*#netpbc\.[\w.]+"[^>]*><code>', html)


def test_code_cells_stay_inside_the_page(site):
    """The site's stylesheet is linked from every page and lets notebook cells scroll sideways."""
    css = (site / "stylesheets" / "extra.css").read_text()
    assert re.search(r"\.jupyter-wrapper[^{]*\.jp-InputArea-editor[^{]*\{[^}]*overflow-x:\s*auto", css, re.S)
    assert re.search(r"\.jp-OutputArea-output img[^{]*\{[^}]*max-width:\s*100%", css, re.S)
    for page in ("index.html", f"notebooks/{NOTEBOOKS[0]}/index.html"):
        assert "stylesheets/extra.css" in (site / page).read_text(), page
