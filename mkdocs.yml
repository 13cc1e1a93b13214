site_name: projection-layers
site_description: Differentiable constraint-space projections for PyTorch, direct policy search, and entropy-constrained PPO/TRPO for Stable-Baselines3.
repo_name: projection-layers
strict: true
# the build's own code (hooks, the API reference's griffe extension) is not a page
exclude_docs: |
  hooks/
theme:
  name: material
  font: false  # system fonts: the site loads nothing from outside, so it works offline
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
# KaTeX ships with the site, so the math renders offline too: docs/vendor/katex holds KaTeX 0.19.1
# (npm package katex: dist/katex.min.js, dist/katex.min.css, dist/fonts/*.woff2, and its LICENSE)
extra_javascript:
  - vendor/katex/katex.min.js
  - javascripts/katex.js
extra_css:
  - vendor/katex/katex.min.css
  - stylesheets/extra.css
hooks:
  - docs/hooks/results_figures.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
nav:
  - Home: index.md
  - Guides:
      - Projection layers: layers.md
      - Direct policy search: search.md
      - PPO and TRPO with an entropy bound: sb3.md
      - Running experiments: experiments.md
  - Results: results.md
  - Performance: performance.md
  - API reference:
      - projection_layers: reference/projection_layers.md
      - rl: reference/rl.md
      - experiments: reference/experiments.md
