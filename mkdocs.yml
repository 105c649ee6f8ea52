# The documentation site: `pip install -e ".[docs]" && mkdocs serve` (CI: `mkdocs build --strict`).
# tests/test_docs_site.py checks that every markdown file under docs/ is in the nav or in not_in_nav.
site_name: formation_env
site_description: Event-triggered rigid formation control as a PettingZoo environment, with an exact event-driven simulator
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - search.highlight
    - toc.follow
  palette:
    - media: "(prefers-color-scheme: light)"
      scheme: default
      toggle:
        icon: material/weather-night
        name: Dark mode
    - media: "(prefers-color-scheme: dark)"
      scheme: slate
      toggle:
        icon: material/weather-sunny
        name: Light mode

extra_css:
  - stylesheets/extra.css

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

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # the docstrings state types in prose and shapes as (B, n, d), not as Google-style "(type)"
            docstring_options:
              warn_missing_types: false
            extensions:
              - docs_ext/sphinx_roles.py:SphinxRoles
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            filters: ["!^_"]
            show_if_no_docstring: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true

nav:
  - Home: index.md
  - The model: model.md
  - The environment: environment.md
  - The exact simulator:
      - After convergence, any horizon: simulator.md
      - "The paper reproduced: figures": paper/figures.md
      - "The paper reproduced: claims": paper/claims.md
      - Sampled against exact: sampled.md
      - The double integrator: double_integrator.md
      - "Double integrator: gamma x damping": double/sweep.md
  - Baselines:
      - Policies: baselines.md
      - The margin rule: margin.md
      - "Margin rule: inter-event times": margin_zeno.md
      - "Margin rule: first evaluation": margin_eval.md
      - The rollout planner: planner.md
  - Learning:
      - Results: learning/results.md
      - Development notes: learning/experiments.md
      - Rollout policy iteration: learning/iteration.md
      - "Algorithms compared: PPO, MAPPO, IPPO, QMIX, ...": learning/algorithms.md
      - "Certified: the shielded shipped policy": certified.md
      - "Certified: the DAgger students (4 seeds)": certified_dagger.md
      - "Certified: the SB3 block, shielded (5 seeds)": certified_sb3_block.md
  - Robustness and noise:
      - Robustness of the triggers: robustness.md
      - Sensing noise: noise.md
      - "Learned: noise and dropout": learning/noise.md
      - "Learned: the noise table": learning/noise_table.md
      - "Learned: one policy across noise levels": learning/noise_range_table.md
      - "Learned: the dropout table": learning/dropout_table.md
      - "Learned: the delay table": learning/delay_table.md
      - Bad inputs and faults: hardening.md
  - Frameworks:
      - Stable-Baselines3: sb3.md
      - Ray RLlib: rllib.md
      - TorchRL: torchrl.md
      - BenchMARL: benchmarl.md
  - Performance:
      - performance.md
      - Benchmarks: bench.md
      - Soak run: soak.md
  - API reference:
      - formation_env: api/formation_env.md
      - formation_env.core: api/core.md
      - baselines: api/baselines.md
      - experiments: api/experiments.md
