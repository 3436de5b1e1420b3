site_name: epvajax
site_description: A differentiable JAX simulator of electro-pneumatic valve actuators
docs_dir: docs
site_dir: site
theme:
  name: readthedocs
markdown_extensions:
  - toc:
      permalink: true
strict: true
nav:
  - Home: index.md
  - Tutorial: tutorial.md
  - Model: MODEL.md
  - Control: CONTROL.md
  - Exhaust: EXHAUST.md
  - Fitting: FITTING.md
  - Formats: FORMATS.md
  - Sweeps: SWEEP.md
  - Design: DESIGN.md
  - Tuning: TUNING.md
  - Results: RESULTS.md
  - API:
      - epvajax: api/epvajax.md
      - epvajax.level_one: api/level_one.md
      - epvajax.level_two: api/level_two.md
      - epvajax.bench: api/bench.md
      - epvajax.intake: api/intake.md
      - epvajax.exhaust: api/exhaust.md
      - epvajax.sweeps: api/sweeps.md
      - epvajax.fitting: api/fitting.md
      - epvajax.design: api/design.md
      - epvajax.tune: api/tune.md
      - epvajax.units: api/units.md
      - epvajax.lsq: api/lsq.md
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_submodules: false
            filters: ["!^_"]
            show_root_heading: false
            show_source: false
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
