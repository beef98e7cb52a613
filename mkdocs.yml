site_name: manifold-control
site_description: >-
  Manifold Control (Erez & Smart, IROS 2007): learning robust controllers of periodic
  hybrid systems such as legged walkers, on JAX in float64.
docs_dir: docs
strict: true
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
nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Command line: cli.md
  - Experiments:
      - Compass gait: compass.md
      - RABBIT: rabbit.md
      - Three-link biped: threelink.md
  - Library:
      - API: api.md
      - Walker contract: walker-contract.md
      - Adding a walker: new-walker.md
      - Gymnasium environments: envs.md
      - RL baseline: rl-baseline.md
  - Analysis:
      - Mean first-passage time: mfpt.md
      - Sweeps over seeds: sweep.md
      - Reproducibility: reproducibility.md
      - Reliability: reliability.md
  - Benchmarks: benchmarks.md
  - Speed: speed.md
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
