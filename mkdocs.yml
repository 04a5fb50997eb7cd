site_name: jsonwalker
site_description: One walking policy for many robot bodies, read from JSON.
docs_dir: docs
exclude_docs: |
  /hooks/
hooks:
  - docs/hooks/results_files.py
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: !relative $config_dir
      check_paths: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Bodies and datasets: bodies.md
  - Grids: grids.md
  - Training and presets: training.md
  - The service and clusters: service.md
  - MLflow: mlflow.md
  - Model zoo and Python API: zoo.md
  - Results: results.md
  - Performance: performance.md
  - Reliability: reliability.md
  - Security: security.md
  - Development: development.md
