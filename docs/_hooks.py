"""mkdocs hooks of the documentation site (mkdocs.yml): the README as the home page, the
notebooks from ``notebooks/``, and links between repository files made links of the site.

* ``index.md`` is generated from ``README.md``.
* ``notebooks/*.ipynb`` are added to the site's files before mkdocs-jupyter renders them, and each
  one that the ``Notebooks`` section of mkdocs.yml's ``nav`` does not list is appended to it.
* Sphinx roles the docstrings use (``:class:`~netpbc.Network```, ``:meth:`...```) become
  cross-references of the API reference (a link where mkdocstrings knows the object, plain code
  otherwise), not raw ``:meth:`` text.
* A relative link of a page (README, ``docs/*.md``) to a page of ``docs/`` or a notebook becomes a link
  to that page of the site. A link to any other file of the repository (source, examples,
  benchmarks) becomes a link to the file on the repository host when ``repo_url`` is set, else
  plain text naming the path.
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parent.parent
_LINK = re.compile(r"(?<!!)\[([^\]]*)\]\(\s*<?([^)\s>]+)>?\s*\)")
_FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")


def on_config(config):
    """Append every notebook of ``notebooks/`` that the navigation's ``Notebooks`` section misses."""
    for section in config["nav"] or []:
        if isinstance(section, dict) and isinstance(section.get("Notebooks"), list):
            listed = section["Notebooks"]
            have = {e if isinstance(e, str) else next(iter(e.values())) for e in listed}
            listed += [f"notebooks/{nb.name}" for nb in sorted((ROOT / "notebooks").glob("*.ipynb"))
                       if f"notebooks/{nb.name}" not in have]
    return config


@event_priority(100)  # before mkdocs-jupyter wraps the notebooks
def on_files(files, config):
    files.append(File.generated(config, "index.md", abs_src_path=str(ROOT / "README.md")))
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        files.append(File(f"notebooks/{nb.name}", str(ROOT), config["site_dir"], config["use_directory_urls"]))
    return files


def _rewrite(target: str, here: str, repo_url: str | None):
    """``(new target or None)`` for a link ``target`` in repository file ``here``."""
    if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*:|^#|^/", target):
        return target
    path, _, anchor = target.partition("#")
    rel = posixpath.normpath(posixpath.join(posixpath.dirname(here), path))
    site = rel[len("docs/"):] if rel.startswith("docs/") else rel if rel.startswith("notebooks/") else None
    if site is not None and (site.endswith((".md", ".ipynb"))):
        page_dir = posixpath.dirname(here[len("docs/"):] if here.startswith("docs/") else "")
        out = posixpath.relpath(site, page_dir or ".")
        return out + (f"#{anchor}" if anchor else "")
    if repo_url:
        return f"{repo_url.rstrip('/')}/blob/main/{rel}" + (f"#{anchor}" if anchor else "")
    return None


def _replace(text: str, target: str, here: str, repo_url: str | None) -> str:
    new = _rewrite(target, here, repo_url)
    if new:
        return f"[{text}]({new})"
    if text.startswith("`"):  # the text names the file already
        return text
    return f"`{target}`" if text == target else f"{text} (`{target}` in the repository)"


def on_page_markdown(markdown, page, config, files):
    here = "README.md" if page.file.src_uri == "index.md" else f"docs/{page.file.src_uri}"
    repo_url = config.get("repo_url")
    out, fence = [], None
    for line in markdown.splitlines():
        m = _FENCE.match(line)
        if m:
            fence = None if fence and m.group(1)[0] == fence[0] else (fence or m.group(1))
        if fence is None:
            line = _LINK.sub(lambda mt: _replace(mt.group(1), mt.group(2), here, repo_url), line)
        out.append(line)
    return "\n".join(out)


_HREF = re.compile(r'href="([^"#:]+\.(?:md|ipynb))(#[^"]*)?"')


# a Sphinx role as the docstrings' markdown renders it: :meth:<code>~pkg.Obj.name</code>, or :func:<code>title <target></code>
_ROLE = re.compile(r":(?:py:)?(?:meth|func|class|attr|mod|data|exc|obj|const):<code>([^<]*)</code>")
_ROLE_TEXT = re.compile(r":(?:py:)?(?:meth|func|class|attr|mod|data|exc|obj|const):`~?\.?([^`]+)`")  # in code blocks
_TITLED = re.compile(r"^(.*?)\s*&lt;(.+)&gt;$")


def _role(m):
    text = m.group(1)
    titled = _TITLED.match(text)
    if titled:
        title, target = titled.group(1), titled.group(2)
    else:
        target = text.lstrip("~.!")
        title = target.rsplit(".", 1)[-1] if text.startswith("~") else target
    ident = target.lstrip("~.!").removesuffix("()")
    return f'<autoref identifier="{ident}" optional><code>{title}</code></autoref>'


def on_page_content(html, page, config, files):
    """Pages: Sphinx roles become optional cross-references (resolved by mkdocs-autorefs after every
    page is rendered). Notebook pages (HTML from nbconvert, no markdown pass): their links to pages of
    ``docs/`` and to other notebooks become links to those pages of the site."""
    if not page.file.src_uri.startswith("notebooks/"):
        return _ROLE_TEXT.sub(lambda m: m.group(1), _ROLE.sub(_role, html))

    def sub(m):
        rel = posixpath.normpath(posixpath.join("notebooks", m.group(1)))
        target = files.get_file_from_path(rel[len("docs/"):] if rel.startswith("docs/") else rel)
        if target is None:
            return m.group(0)
        return f'href="{target.url_relative_to(page.file)}{m.group(2) or ""}"'

    return _HREF.sub(sub, html)
