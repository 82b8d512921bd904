site_name: kbjax
site_description: Koopman bilinear identification and K-BMPC in JAX
repo_name: kbjax
docs_dir: docs
strict: true
exclude_docs: |
  *.py
hooks:
  - docs/gen_pages.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - toc.follow
    - search.highlight
    - content.code.copy

extra_css:
  - stylesheets/extra.css

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Command line: cli.md
  - Bring your own system: own-system.md
  - Notebooks: []  # filled from the notebooks/ folder by docs/gen_pages.py
  - Results: results.md
  - Benchmarks: benchmarks.md
  - API reference:
      - api/index.md
      - Systems and simulation: api/systems.md
      - Identification: api/identification.md
      - MPC: api/mpc.md
      - Monte Carlo: api/montecarlo.md
      - Design by the closed loop: api/design.md
      - Planning: api/planning.md
      - Studies and figures: api/studies.md
      - Utilities: api/utilities.md

markdown_extensions:
  - mdx_breakless_lists  # docstrings start lists right under a line, e.g. `**Arguments:**`
  - sane_lists  # an ordered list keeps its first number (docstrings continue one after a paragraph)
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false
      include_source: true
      cache: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_if_no_docstring: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]
