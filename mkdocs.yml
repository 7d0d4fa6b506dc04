site_name: neckjax
site_description: A differentiable JAX simulator of the human head and neck for head-impact research
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections

nav:
  - Home: index.md
  - The model: model.md
  - Formats: formats.md
  - JSON Schemas of the inputs: schemas.md
  - The study: study.md
  - Planar runs: planar-runs.md
  - Study next to the paper: study-comparison.md
  - Study with the NBDL calibration: study-calibrated.md
  - Fitting: fitting.md
  - Sensitivity: sensitivity.md
  - Head kinematics and injury metrics: head-kinematics.md
  - Validation against volunteers (NBDL): validation-nbdl.md
  - Sweeps and scaling: sweeps.md
  - OpenSim round trip: opensim.md
  - Solver and gradients: solver.md
  - Checks: checks.md
  - Bad inputs and faults: bad-inputs.md
  - Benchmarks: benchmarks.md
  - Python: python.md
  - Architecture: architecture.md
  - API reference: api.md
  - Changelog: changelog.md

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              # several docstrings document parameters together ("q, u: ...")
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
