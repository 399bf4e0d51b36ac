site_name: firmware_py
site_description: On-board formation-control runtime for car-like robots, with a hardware-in-the-loop simulator
docs_dir: docs

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

# docs/results/ holds the generated result tables: fragments included into the pages by
# pymdownx.snippets, not pages of their own
exclude_docs: |
  results/

markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.snippets:
      base_path: [docs]
      check_paths: true
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # the repository's top-level folders (controllers/, estimator/, drivers/, hil/) are the
          # subpackages firmware_py.controllers, ... once installed; read statically from the
          # tree, they are found by their folder names (::: controllers.sdre)
          paths: ["."]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_if_no_docstring: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            separate_signature: true
            show_signature_annotations: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Scenarios: scenarios.md
  - The robot: robot.md
  - Commissioning: commissioning.md
  - Base station: base-station.md
  - Logs and replay: logs.md
  - Controllers: controllers.md
  - Estimator: estimator.md
  - Drivers: drivers.md
  - The HIL world: hil-world.md
  - Reliability: reliability.md
  - Performance: performance.md
  - Results: results.md
  - Design notes: design.md
  - API reference:
      - api/index.md
      - Controllers: api/controllers.md
      - Navigation filter: api/estimator.md
      - Device codecs: api/drivers.md
      - On-board runtime: api/runtime.md
  - Reference:
      - Parameters: parameters.md
      - Robot configuration: robot-config.md
      - Scenario format: scenario-format.md
