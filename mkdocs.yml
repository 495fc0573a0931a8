site_name: fracjoint
site_description: Robust fractional-order PI^λ voltage control of flexible-joint, electrically driven robots, in CasADi
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]  # fracjoint.* maps onto the top-level folders: read them as they are
          options:
            show_source: false
            docstring_style: numpy
            show_root_heading: true
            heading_level: 2
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Models and your robot: models.md
      - Fractional operators: operators.md
      - Simulation and generated C: simulation.md
      - On a microcontroller: microcontroller.md
      - Stability: stability.md
      - Robust design: robust.md
      - Identification: identification.md
      - Monte Carlo and clusters: montecarlo.md
      - FMI export: fmi.md
  - Design reference: design.md
  - Contributing: contributing.md
  - API reference: api.md
validation:
  links:
    not_found: warn
    anchors: warn
