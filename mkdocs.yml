# The documentation site:  pip install -e '.[docs]' && mkdocs build --strict
# (mkdocs serve for a live preview). The reference pages are generated from the code
# by docs/gen_reference.py, which also runs as the hook below: before each build it
# rewrites a stale generated page, and it drops nav entries of pages that do not exist
# (yet), adding any other top-level page under "More".
site_name: imupipe
site_description: IMU data pipelines and IMU log tooling; the ArduIMU+ V3 thesis DCM algorithm
site_dir: build/site
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

hooks:
  - docs/gen_reference.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            docstring_style: sphinx
            filters: ["!^_"]

exclude_docs: |
  *.py
  __pycache__/

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - attr_list
  - pymdownx.highlight
  - pymdownx.superfences

nav:
  - Home: index.md
  - Getting started:
      - Install: install.md
      - First run: first-run.md
  - Guides:
      - Architecture: architecture.md
      - Algorithm: algorithm.md
      - Serial and the board: serial.md
      - Calibrating your board: calibration.md
      - Log formats: formats.md
      - Viewing in Foxglove: viewing.md
      - Flight logs and joins: flight-logs.md
      - Accuracy: accuracy.md
      - Scaling: scaling.md
      - Reliability: reliability.md
  - Plugins:
      - Writing plugins: plugins.md
      - Hooks: hooks.md
  - Reference:
      - Graph: reference/graph.md
      - Command line: reference/cli.md
      - Plugin API: reference/api.md
