# The documentation site: `.venv/bin/python -m mkdocs build --strict` (or `serve` to preview).
# Builds offline: no fonts or scripts from a CDN, math written in plain Unicode.
site_name: IRC Lab Service
site_description: Inverse Rational Control for behavioural labs, on the catching-fireflies task.
docs_dir: docs
strict: true

theme:
  name: material
  font: false  # system fonts: nothing fetched from Google Fonts
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
  palette:
    scheme: default

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      use_pygments: true

plugins:
  - search

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Data contract: data-contract.md
  - API: api.md
  - Python client: client.md
  - Science:
      - The task: science/task.md
      - The agent's belief: science/belief.md
      - The ensemble: science/ensemble.md
      - The inverse: science/inverse.md
      - Intervals and warnings: science/intervals.md
      - Comparing models: science/comparing.md
      - Exports (ArviZ, Parquet): science/exports.md
  - Operations:
      - Deployment: operations/deployment.md
      - Settings: operations/settings.md
      - API keys and audit: operations/keys.md
      - Quotas: operations/quotas.md
      - Data deletion: operations/data-deletion.md
      - Scaling: operations/scaling.md
      - Backups: operations/backups.md
  - Design:
      - design/index.md
      - Latent noise held fixed: design/latent-noise.md
      - Linearised proposal: design/linearised-proposal.md
      - Prefix tree and actor passes: design/prefix-tree.md
      - Boosted filter: design/boosted-filter.md
      - Multi-start: design/multi-start.md
      - Basin search: design/basin-search.md
      - Sensory check: design/sensory-check.md
      - Fisher scoring: design/scoring.md
      - Denoised information: design/denoised-information.md
      - Landing rules: design/landing-rules.md
      - Particle budget: design/particle-budget.md
      - Refinement: design/refinement.md
      - Laplace intervals: design/laplace-intervals.md
      - Paired variance: design/paired-variance.md
      - Non-convergence warning: design/non-convergence-warning.md
      - Training under θ: design/theta-world-training.md
      - Ensemble likelihood: design/ensemble-likelihood.md
      - Between-network spread: design/between-network.md
      - Goodness of fit: design/goodness-of-fit.md
      - Group fits: design/group-fits.md
      - Experiment design: design/experiment-design.md
  - History:
      - Measurements: history/measurements.md
