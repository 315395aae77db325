site_name: nanocal
site_description: System identification and calibration of compliant nano-positioning stages
docs_dir: docs
site_dir: site
strict: true
validation:
  links:
    anchors: warn
    unrecognized_links: warn
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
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
            show_root_full_path: false
            heading_level: 3
            members_order: source
            merge_init_into_class: true
            show_if_no_docstring: false
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Your own stage: own-stage.md
  - Data files and reading options: data.md
  - The main job, calibrate: calibrate.md
  - Identification and compare: identification.md
  - Diagnosis and effects: diagnosis.md
  - Many stages, batch: batch.md
  - The controller and the thesis rig: controller.md
  - Commands: commands.md
  - Reports, run.json and limits: reports.md
  - Python API: python.md
  - API reference: api.md
  - Benchmarks: benchmarks.md
  - Testing and CI: testing.md
  - Architecture: architecture.md
