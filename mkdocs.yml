site_name: anticipax
site_description: Motion-captured characters that anticipate impacts, in JAX
docs_dir: docs
strict: true
theme:
  name: readthedocs
nav:
  - Home: index.md
  - Design: design.md
  - Guide:
      - First steps: guide/first-steps.md
      - Threats and rules: guide/threats.md
      - Balance: guide/balance.md
      - The response: guide/response.md
      - The impact, simulated: guide/simulate.md
      - Seeing a response: guide/viewing.md
      - Checking motions in tests: guide/testing.md
      - Tuning: guide/tuning.md
      - Datasets: guide/datasets.md
      - Characters: guide/characters.md
      - Command line: guide/cli.md
      - Notebooks: guide/notebooks.md
  - Benchmarks: benchmarks.md
  - API reference:
      - anticipax: api/index.md
      - anticipax.dynamics: api/dynamics.md
      - anticipax.io: api/io.md
      - anticipax.viz: api/viz.md
      - anticipax.testing: api/testing.md
      - anticipax.quaternion: api/quaternion.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            members_order: source
            show_root_heading: false
            show_if_no_docstring: false
            filters: ["!^_"]
            show_signature_annotations: false
            separate_signature: true
markdown_extensions:
  - toc:
      permalink: true
  - admonition
hooks:
  - docs/hooks.py
