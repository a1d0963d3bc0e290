site_name: fxjax
site_description: First-excursion probabilities of stochastic linear systems (Greytak & Hover 2011) in JAX.
repo_name: fxjax
docs_dir: docs
strict: true  # broken links, references and missing pages fail the build (`mkdocs build --strict`)
exclude_docs: |
  execute_notebooks.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      primary: white
      accent: amber
      toggle:
        icon: material/weather-night
        name: Switch to dark mode
    - scheme: slate
      primary: black
      accent: amber
      toggle:
        icon: material/weather-sunny
        name: Switch to light mode
  icon:
    logo: material/chart-bell-curve

markdown_extensions:
  - admonition
  - pymdownx.arithmatex:     # keeps `$...$` in docstrings intact (shown as TeX; no MathJax is loaded)
      generic: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.snippets:
      base_path: ["."]   # benchmarks/results/*.md are included as generated
      check_paths: true
  - tables
  - toc:
      permalink: "¤"
      toc_depth: 3

validation:
  omitted_files: info   # a page missing from the nav is still built; add it to `nav`
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - mkdocs-jupyter:
      # docs/notebooks/ holds the executed copies of notebooks/*.ipynb, with their figures,
      # written by `python docs/execute_notebooks.py`; rendered as committed.
      execute: false
      include: ["notebooks/*.ipynb"]
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: null      # docstrings are markdown (diffrax's style)
            heading_level: 3
            members_order: source
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_bases: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            show_symbol_type_heading: true
            show_if_no_docstring: false
            filters: ["!^_", "^__init__$", "^__call__$"]
            merge_init_into_class: true

nav:
  - Home: index.md
  - Getting started: getting_started.md
  - Concepts:
      - The model: model.md
      - Hazards and their derivations: hazards.md
      - Switch-on, removal and jumps: switching.md
      - Low damping: low_damping.md
      - The default engine and its error control: quadrature.md
      - Log space, float32 and float64: numerics.md
      - A known drift (nonzero mean): drift.md
      - "Regions: a two-channel output in a polygon": regions.md
      - Rare events and importance sampling: rare_events.md
  - How-to guides:
      - Score many corridors: guides/batch.md
      - Optimise a path: guides/optimise.md
      - Several devices: guides/devices.md
      - Validate with Monte Carlo: guides/monte_carlo.md
      - Write your own hazard: guides/custom_hazard.md
  - Notebooks:
      - The paper's examples: notebooks/paper_examples.ipynb
      - Path optimisation: notebooks/path_optimisation.ipynb
  - Benchmarks: benchmarks.md
  - Accuracy: accuracy.md
  - "Note: batched LAPACK deadlock": xla_cpu_lapack_deadlock.md
  - API reference: api.md
  - Changelog: changelog.md
