# The documentation site: `make install-docs`, then `make docs` (mkdocs build --strict, into site/).
site_name: crossllm
site_description: One LLM per robot, a UCB1 bandit over refinement modes, a policy-conditioned Double DQN, a shared board.
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

extra_css:
  - stylesheets/extra.css

extra_javascript:
  - javascripts/mermaid.min.js  # fetched by `make docs` (git-ignored); without it, from unpkg

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  # docs/index.md includes the README's results tables (one copy, generated: tests/contract/results.py)
  - pymdownx.snippets:
      check_paths: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format

# Every check a warning, so that --strict makes each fatal: a page left out of the nav, a nav entry
# or a link to a page that is not there, a link to a missing anchor, an absolute or unrecognised link.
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

nav:
  - Home: index.md
  - Using it:
      - Running your own configuration: running.md
      - Configurations and presets: configurations.md
      - LLMs: llms.md
      - Outputs and reproducing a run: outputs.md
      - Campaigns: campaigns.md
      - Python API: python-api.md
      - Deployment: deployment.md
      - Watching a run: live-view.md
      - Environments: environments.md
      - ROS 2 over rmw_zenoh: ros2.md
  - How it works:
      - Architecture: architecture.md
      - Rounds are transactions: transactions.md
      - Hostile input: hostile-input.md
      - Security: security.md
      - Decisions where the paper is silent: decisions.md
  - Quality:
      - Testing: testing.md
      - Benchmarks: benchmarks.md
      - Libraries and why: libraries.md
