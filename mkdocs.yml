# The docs site: mkdocs-material + mkdocstrings (as pyomeca does). `make docs` builds it with
# warnings as errors (`mkdocs build --strict`); CI runs that after `make lint`.
site_name: mcmc_coord
site_description: Monte Carlo exploration of muscle coordination in walking
docs_dir: docs
site_dir: site
exclude_docs: |
  _gen/
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
plugins:
  - search
  - gen-files:
      scripts:
        - docs/_gen/gen_pages.py
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            filters: ["!^_"]
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - What a run does: guide/index.md
      - Samplers and diagnostics: guide/sampling.md
      - Workers, resume, faults: guide/running.md
      - Clusters: cluster.md
      - The optimisation: guide/optimisation.md
      - EMG-constrained runs, modes, calibration: guide/emg-modes.md
      - EMG processing: emg.md
      - Analysis, reports, cohorts: guide/analysis.md
      - Statistics: statistics.md
      - Sim-to-real diagnosis: guide/diagnose.md
      - Data: guide/data.md
      - Python API: guide/python-api.md
      - Notebooks:
          - Gallery: guide/notebooks/index.md
          - guide/notebooks/00_quickstart.md
          - guide/notebooks/01_bands.md
          - guide/notebooks/02_emg_vs_unconstrained.md
          - guide/notebooks/03_extreme_strategies.md
          - guide/notebooks/04_cohorts.md
          - guide/notebooks/05_papers.md
          - guide/notebooks/06_band_edges.md
  - Reference:
      - Configuration: reference/configuration.md
      - Run folder: reference/run-folder.md
      - Command line: reference/cli.md
      - Python API: reference/api.md
  - Validation: validation.md
  - Performance:
      - Benchmarks: performance.md
      - Replica exchange and small batches: performance-notes.md
  - Reliability: reliability.md
  - Architecture: architecture.md
  - Limitations: limitations.md
  - Development: development.md
# links to missing pages or anchors are warnings, so the strict build fails on them
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
