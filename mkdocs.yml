# The documentation site: `.venv/bin/pip install -e '.[docs]' && .venv/bin/mkdocs build --strict`
# (site/ is written; the notebooks are executed, so their figures appear). NETPBC_DOCS_EXECUTE=false
# renders them without running them (what tests/test_docs_site.py does, to stay fast).
site_name: netpbc
site_description: Passivity-based distributed control of networked Euler-Lagrange robots in JAX
docs_dir: docs
exclude_docs: |
  _hooks.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Theory: THEORY.md
  - Architecture: ARCHITECTURE.md
  - Extending: EXTENDING.md
  - Tuning: TUNING.md
  - Sweeps: SWEEPS.md
  - Notebooks:
      - notebooks/01_paper_section5.ipynb
      - notebooks/02_heterogeneous_arms.ipynb
      - notebooks/03_gain_tuning.ipynb
      - notebooks/04_monte_carlo.ipynb
      - notebooks/05_robustness.ipynb
  - API reference:
      - api/index.md
      - Networks and simulation: api/core.md
      - Models: api/models.md
      - Laws: api/controllers.md
      - Certificates: api/certify.md
      - Sweeps and sampling: api/sweeps.md
      - Scenario files: api/scenario.md
      - Saving results: api/io.md
      - Figures: api/plotting.md
      - Tuning: api/tuning.md
hooks:
  - docs/_hooks.py
markdown_extensions:
  - toc:
      permalink: true
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}
  - tables
  - admonition
  - pymdownx.superfences
  - pymdownx.arithmatex:  # $...$ and $$...$$ become maths, typeset by MathJax (docs/javascripts/mathjax.js)
      generic: true
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
extra_css:
  - stylesheets/extra.css
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: !ENV [NETPBC_DOCS_EXECUTE, true]
      allow_errors: false
      include_source: true
validation:
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
