site_name: nejax
site_description: >-
  Simulate, differentiate and tune Nash-equilibrium-seeking dynamics for networked
  agents that reject disturbances (JAX).
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  # The system's fonts: the theme's default (Roboto) would be fetched from a CDN.
  font: false
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - toc.follow
    - content.code.copy
    - search.suggest
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      accent: indigo
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      primary: indigo
      accent: indigo
      toggle:
        icon: material/weather-sunny
        name: Light mode

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

# The notebooks live in `notebooks/` (the test suite executes them there): one hook adds
# them to the site as pages, which mkdocs-jupyter renders with their stored outputs
# (`execute: false`), and points their `../docs/*.md` links at the site's pages.
# Another writes the `nejax --help` texts into cli.md. The last typesets every formula
# with KaTeX at build time (`docs/katex/`): the site loads nothing from the network
# and runs no script for its maths.
hooks:
  - docs/_hooks/notebooks.py
  - docs/_hooks/cli_help.py
  - docs/_hooks/maths.py
exclude_docs: |
  _hooks/
  _snippets/
  /katex/katex.min.js
watch:
  - nejax
  - notebooks

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - def_list
  - tables
  - toc:
      permalink: true
  # `$...$` is maths even when it ends in a space (`$1 - $ after / before`), as in
  # MathJax and Jupyter; docs/_hooks/maths.py typesets it.
  - pymdownx.arithmatex:
      generic: true
      smart_dollar: false
  - pymdownx.details
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_css:
  - katex/katex.min.css

plugins:
  - search
  - autorefs
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false
      ignore_h1_titles: true
      include_source: true
      cache: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            # The docstrings are diffrax-style Markdown (`**Arguments:**` lists,
            # `$...$` maths), not Google/NumPy sections: render them as Markdown.
            docstring_style: null
            show_root_heading: true
            show_root_full_path: false
            show_root_toc_entry: true
            show_source: false
            show_bases: false
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            line_length: 88
            members_order: source
            heading_level: 2
            # Classes list their documented public methods and properties (their
            # fields are described in the class docstring, and undocumented members
            # are left out).
            merge_init_into_class: true
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - Games and costs: concepts/games.md
      - Agents: concepts/agents.md
      - The paper's closed loops: concepts/closed-loops.md
      - Exosystems and observers: concepts/exosystems.md
  - Guides:
      - Monte-Carlo: guides/montecarlo.md
      - Tuning gains: guides/tuning.md
      - Certificates: guides/certificates.md
      - Sharding and jax.distributed: guides/sharding.md
      - Checkpoints: guides/checkpoints.md
      - Compilation cache: guides/compilation-cache.md
      - Robustness (noise, mismatch): guides/robustness.md
      - Write your own algorithm: guides/your-own-law.md
      - Networks as they are: guides/networks.md
  - Command line: cli.md
  - The paper's experiments: paper.md
  - The paper, in our words: paper-notes.md
  - Examples:
      - Quickstart: notebooks/01_quickstart.ipynb
      - Sensor network: notebooks/02_sensor_network.ipynb
      - OSNR game: notebooks/03_osnr_game.ipynb
      - Gain tuning: notebooks/04_gain_tuning.ipynb
      - Your own game: notebooks/05_your_own_game.ipynb
      - Robustness: notebooks/06_robustness.ipynb
      - Worst cases and robust tuning: notebooks/07_robust_tuning.ipynb
      - Four laws on one game: notebooks/08_laws.ipynb
      - Communication and failing links: notebooks/09_networks.ipynb
  - API reference:
      - Overview: api/index.md
      - Games: api/game.md
      - Graphs: api/graph.md
      - Networks: api/networks.md
      - Disturbances: api/disturbance.md
      - Agents: api/agents.md
      - Laws: api/laws.md
      - Closed loop: api/closed-loop.md
      - simulate and Solution: api/simulate.md
      - Monte-Carlo: api/montecarlo.md
      - Tuning: api/tune.md
      - Losses: api/losses.md
      - Certificates: api/certify.md
      - Exact losses and worst cases: api/exact.md
      - Noise and linear response: api/noise.md
      - Scenarios: api/scenarios.md
      - Plots: api/plot.md
      - Compilation cache: api/cache.md
