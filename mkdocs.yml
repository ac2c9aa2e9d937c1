site_name: trajrep
site_description: >-
  Trajectory reproduction, tracking and constrained planning for nonholonomic systems in JAX:
  the endogenous configuration space approach's θ-flow, Gauss-Newton, multiple shooting and an
  interior point on a Riccati recursion.
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _griffe_roles.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.suggest
    - toc.follow
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/weather-sunny
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: "¤"
      toc_depth: 3
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

plugins:
  - search
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # The docstrings document some parameters together ("rtol, atol: ..."),
              # and some parameters are untyped (they accept many kinds).
              warn_unknown_params: false
              warn_missing_types: false
            extensions:
              - docs/_griffe_roles.py
            heading_level: 2
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_bases: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            filters: ["!^_"]
            show_if_no_docstring: false
            docstring_section_style: list

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - How-to guides:
      - Your own system: guides/your-own-system.md
      - Tracking: guides/tracking.md
      - Planning with constraints: guides/planning.md
      - Receding horizon: guides/receding-horizon.md
      - Gradients: guides/gradients.md
      - Batches and devices: guides/batches.md
      - Command line: guides/cli.md
      - Which method: guides/which-method.md
  - The paper:
      - Reproduction: paper.md
      - How trajrep differs: differences.md
  - Benchmarks: benchmarks.md
  - Design: design.md
  - Notebooks:
      - Overview: notebooks.md
      - The paper's simulations: notebooks/01_paper_simulations.ipynb
      - Your own system: notebooks/02_custom_system.ipynb
      - Computation classes: notebooks/03_computation_classes.ipynb
      - Co-design: notebooks/04_codesign.ipynb
      - Methods compared: notebooks/05_methods.ipynb
      - Constraints: notebooks/06_constraints.ipynb
  - API:
      - Overview: api/index.md
      - Solving: api/solve.md
      - Problems: api/problem.md
      - Solvers: api/solvers.md
      - Solutions: api/solution.md
      - Constraints: api/constraints.md
      - Integrators and Jacobians: api/integrators.md
      - Applications: api/applications.md
      - trajrep.paper: api/paper.md
      - trajrep.planning: api/planning.md
      - trajrep.systems: api/systems.md
      - trajrep.plot: api/plot.md
      - trajrep.cli: api/cli.md
