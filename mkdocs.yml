site_name: oaaformer
site_description: Learned point cloud registration (OAAFormer) on a fast C++17 core
docs_dir: docs
site_dir: site
strict: true
theme:
  name: mkdocs
nav:
  - Home: index.md
  - Guides:
      - Registering your scans: guide/registering.md
      - Evaluating: guide/evaluating.md
      - Training and fine-tuning: guide/training.md
      - C++ ops and estimators: guide/ops.md
      - Tools: guide/tools.md
  - Design: design.md
  - Benchmarks: benchmarks.md
  - Model card: model_card.md
  - API reference:
      - Registration API: api/api.md
      - Ops: api/ops.md
      - Pose estimators: api/registration.md
      - Files and checkpoints: api/io.md
      - Configs: api/config.md
      - Data: api/data.md
      - Model and losses: api/model.md
      - Metrics: api/metrics.md
      - Figures: api/viz.md
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_if_no_docstring: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
