# The documentation site: .venv/bin/pip install -e '.[docs]'
#   .venv/bin/python -m mkdocs build --strict   (into site/)
#   .venv/bin/python -m mkdocs serve            (http://127.0.0.1:8000, rebuilt on edits)
site_name: hydraulic-hil
site_description: >-
  Hardware-in-the-loop CAN gateway for valve-controlled hydraulic actuators: DIARC/DARC
  control, online parameter estimation, plant emulator.
docs_dir: docs
site_dir: site

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - search.highlight
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo

# docs/hooks.py writes reference/cli.md from the argparse parsers.
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
  figures.sh
  __pycache__/

markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  # Lists as GitHub reads them: the pages came from the README, whose list items continue
  # (tables, paragraphs) at 2 spaces, not Python-Markdown's 4.
  - mdx_truly_sane_lists:
      nested_indent: 2

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: false
            show_root_toc_entry: false
            heading_level: 2
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            show_symbol_type_heading: true
            filters: ["!^_"]

# --strict turns each of these warnings into a failed build.
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Results: results.md
  - Using it: usage.md
  - Deploying on a valve bus: deploying.md
  - Offline analysis: analysis.md
  - Faults: faults.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - Known limits: limits.md
  - Tests: testing.md
  - Reference:
      - Command line: reference/cli.md
      - API:
          - gateway.assembler: reference/api/gateway.assembler.md
          - gateway.cycle: reference/api/gateway.cycle.md
          - gateway.kernel: reference/api/gateway.kernel.md
          - gateway.controller: reference/api/gateway.controller.md
          - gateway.pid: reference/api/gateway.pid.md
          - gateway.estimator: reference/api/gateway.estimator.md
          - gateway.actuator: reference/api/gateway.actuator.md
          - gateway.measurement: reference/api/gateway.measurement.md
          - gateway.trajectory: reference/api/gateway.trajectory.md
          - gateway.codec: reference/api/gateway.codec.md
          - gateway.config: reference/api/gateway.config.md
          - gateway.timing: reference/api/gateway.timing.md
          - gateway.supervision: reference/api/gateway.supervision.md
          - gateway.verdict: reference/api/gateway.verdict.md
          - hydraulic_hil_dbc.profile: reference/api/hydraulic_hil_dbc.profile.md
          - gateway.simulate: reference/api/gateway.simulate.md
          - gateway.sweep: reference/api/gateway.sweep.md
          - gateway.analysis: reference/api/gateway.analysis.md
          - gateway.recording: reference/api/gateway.recording.md
          - gateway.session: reference/api/gateway.session.md
          - plant_emulator.dynamics: reference/api/plant_emulator.dynamics.md
          - plant_emulator.sensors: reference/api/plant_emulator.sensors.md
          - plant_emulator.params: reference/api/plant_emulator.params.md
          - plant_emulator.faults: reference/api/plant_emulator.faults.md
