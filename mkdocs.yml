site_name: mmflow
site_description: Ground-truth human motion flow from raw mmBody radar, and the DiFF model trained on it
docs_dir: docs
site_dir: site
use_directory_urls: false
theme:
  name: material
  features: [navigation.sections, content.code.copy]
exclude_docs: |
  hooks.py
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            docstring_style: google
            show_root_heading: true
            members_order: source
            show_if_no_docstring: false
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - mkdocs-click
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Real mmBody: real-mmbody.md
  - How the ground truth is made: ground-truth.md
  - How far to trust it: trust.md
  - The shard schema: schema.md
  - Exports: exports.md
  - The models: models.md
  - Training on GPUs and nodes: training.md
  - Results: results.md
  - Speed: speed.md
  - Guarantees: guarantees.md
  - Commands: commands.md
  - API reference:
      - mmflow_data: api/mmflow_data.md
      - diff_model: api/diff_model.md
  - Development: development.md
