"""Every reference in the repository's code and docs points into the repository.

* No file cites the project's old out-of-tree spec (the theory lives in ``docs/THEORY.md``).
* Every relative markdown link (in ``.md`` files and notebook markdown cells) names a file or
  folder of the repository, and its ``#anchor`` names a heading (GitHub's slug) or an
  ``<a id="...">`` of the target.
* Every citation of a repository-relative document in any text file (docstrings, comments,
  TOML, notebooks), e.g. ``docs/THEORY.md#passive-forces``, names an existing file and anchor.
* The README's two commands are there, and what they rely on is declared in pyproject.toml.

Plain text processing only (no JAX): fast.
"""

from __future__ import annotations

import functools
import json
import re
import subprocess
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SELF = Path(__file__).resolve().relative_to(ROOT).as_posix()
OLD_SPEC = "NOTES" + ".md"  # built so that this file does not cite it
README_COMMANDS = [
    "python3 -m venv .venv && .venv/bin/pip install -q -e . && .venv/bin/netpbc paper",
    "python3 -m venv .venv && .venv/bin/pip install -q -e '.[test]' && .venv/bin/python -m pytest -n 2 -q --durations=20",
    '.venv/bin/python -m pytest -n 2 -q -m "not slow"',  # the edit loop: the tests marked slow left out
]

_FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
_HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
_HTML_ANCHOR = re.compile(r"<a\s+(?:id|name)\s*=\s*\"([^\"]+)\"")
_LINK = re.compile(r"\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_INLINE_CODE = re.compile(r"`[^`\n]*`")
# a repository-relative document: a top-level folder, a path, .md or .ipynb, an optional anchor
_CITATION = re.compile(r"(?<![\w/.-])(?:\.\./)*([A-Za-z_][\w-]*/[\w./-]*?\.(?:md|ipynb))(#[\w-]+)?")


@functools.lru_cache(maxsize=None)
def _files() -> dict[str, str]:
    """``{path: text}`` of the tracked (and new, not ignored) text files."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT, capture_output=True, check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the file list comes from git")
    files = {}
    for name in sorted(set(out.decode().split("\0")) - {""}):
        path = ROOT / name
        if not path.is_file():
            continue
        try:
            files[name] = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:  # images and other binaries
            continue
    return files


def _markdown(name: str, text: str) -> str:
    """The markdown of a file: itself, or a notebook's markdown cells."""
    if name.endswith(".ipynb"):
        cells = json.loads(text)["cells"]
        return "\n\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")
    return text


def _prose_lines(markdown: str):
    """``(line_number, line)`` outside fenced code blocks."""
    fence = None
    for i, line in enumerate(markdown.splitlines(), 1):
        m = _FENCE.match(line)
        if m:
            mark = m.group(1)
            if fence is None:
                fence = mark
            elif mark[0] == fence[0] and len(mark) >= len(fence):
                fence = None
            continue
        if fence is None:
            yield i, line


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation but ``-``/``_`` dropped, spaces to ``-``."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
    text = re.sub(r"<[^>]+>", "", text).strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    """Every anchor a markdown text defines: heading slugs (``-1``, ``-2`` for repeats) and HTML ids."""
    found: set[str] = set()
    count: dict[str, int] = {}
    for _, line in _prose_lines(markdown):
        m = _HEADING.match(line)
        if m:
            base = slug(m.group(2))
            k = count.get(base, 0)
            count[base] = k + 1
            found.add(base if k == 0 else f"{base}-{k}")
        found.update(_HTML_ANCHOR.findall(line))
    return found


@functools.lru_cache(maxsize=None)
def _anchors_of(rel: str) -> frozenset[str]:
    path = ROOT / rel
    return frozenset(anchors(_markdown(rel, path.read_text(encoding="utf-8"))))


def _check_target(target: Path, anchor: str | None) -> str | None:
    """None if ``target`` (absolute) exists in the repository and defines ``anchor``; else why not."""
    try:
        rel = target.resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return f"{target} is outside the repository"
    if not target.exists():
        return f"{rel} does not exist"
    if anchor and target.is_file() and rel.endswith((".md", ".ipynb")) and anchor not in _anchors_of(rel):
        return f"{rel} has no anchor #{anchor}"
    return None


def broken_links(name: str, markdown: str, base: Path) -> list[str]:
    """Relative links of a markdown text (file ``name`` in folder ``base``) that do not resolve."""
    bad = []
    own = None
    for i, line in _prose_lines(markdown):
        for target in _LINK.findall(_INLINE_CODE.sub("", line)):
            if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*:", target):  # http:, https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            if not path:
                own = anchors(markdown) if own is None else own
                why = None if anchor in own else f"no anchor #{anchor} in this file"
            else:
                why = _check_target(base / path, anchor or None)
            if why:
                bad.append(f"{name}:{i}: ({target}): {why}")
    return bad


def test_slug_matches_github():
    assert slug("Cor. 1: Slotine-Li synchronisation") == "cor-1-slotine-li-synchronisation"
    assert slug("Section 5's missing graph") == "section-5s-missing-graph"
    assert slug("The v_r of Theorem 1") == "the-v_r-of-theorem-1"
    assert slug("The bound on lambda_max(M) along a trajectory") == "the-bound-on-lambda_maxm-along-a-trajectory"
    assert slug("Integrators (`simulate(method=...)`)") == "integrators-simulatemethod"
    assert anchors("# A\n## A\n```\n# not a heading\n```\n<a id=\"x-y\"></a>\n") == {"a", "a-1", "x-y"}


def test_checker_catches_broken_links(tmp_path):
    text = "[ok](#a)\n# A\n[bad anchor](#b) [missing](no_such_file.md) [web](https://example.org)\n"
    bad = broken_links("x.md", text, ROOT)
    assert len(bad) == 2 and "#b" in bad[0] and "no_such_file.md" in bad[1]
    assert broken_links("x.md", "[t](docs/THEORY.md#no-such-section)", ROOT) == [
        "x.md:1: (docs/THEORY.md#no-such-section): docs/THEORY.md has no anchor #no-such-section"
    ]


def test_no_file_cites_the_old_spec():
    hits = [f"{name}:{i}" for name, text in _files().items() if name != SELF
            for i, line in enumerate(text.splitlines(), 1) if OLD_SPEC in line]
    assert not hits, f"{OLD_SPEC} is not in the repository; cite docs/THEORY.md instead: {hits}"


def test_markdown_links_resolve():
    bad = []
    for name, text in _files().items():
        if name.endswith((".md", ".ipynb")):
            bad += broken_links(name, _markdown(name, text), (ROOT / name).parent)
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_document_citations_resolve():
    top = {p.name for p in ROOT.iterdir() if p.is_dir()}
    bad, seen = [], 0
    for name, text in _files().items():
        if name == SELF:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            for path, anchor in _CITATION.findall(line):
                if path.split("/", 1)[0] not in top:
                    continue
                seen += 1
                why = _check_target(ROOT / path, anchor[1:] or None)
                if why:
                    bad.append(f"{name}:{i}: {path}{anchor}: {why}")
    assert seen > 0
    assert not bad, "citations of documents that do not exist:\n" + "\n".join(bad)


def test_theory_sections_exist():
    have = _anchors_of("docs/THEORY.md")
    for a in ("notation-and-conventions", "agent-model-and-the-christoffel-c", "arcak-baseline-diffusive-coupling",
              "prop-1-artificial-springs", "cor-1-slotine-li-synchronisation", "prop-2-backstepping-synchronisation",
              "tight-rates-per-agent-and-per-edge", "passive-forces", "certificates", "certificates-and-tight-rates",
              "what-the-paper-leaves-open-or-gets-wrong", "what-the-paper-leaves-open"):
        assert a in have, a


def test_readme_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    m = re.search(r"```(?:bash|sh|console)?\n(.*?)```", readme, re.S)
    assert m, "README.md has no code block"
    assert [s.strip() for s in m.group(1).splitlines() if s.strip()] == README_COMMANDS
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    assert project["scripts"]["netpbc"].startswith("netpbc")  # .venv/bin/netpbc paper
    test_extra = " ".join(project["optional-dependencies"]["test"])
    assert "pytest" in test_extra and "xdist" in test_extra  # -m pytest -n 2
