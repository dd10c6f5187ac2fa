site_name: stablenode-policy
site_description: Provably stable robot motion learned from demonstrations with Stable Neural ODEs
docs_dir: docs
site_dir: runs/site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Results:
      - Lift: lift.md
      - Peers (robomimic's BC-RNN): peers.md
      - LASA: lasa.md
      - Can and Square: tasks.md
  - Guides:
      - Commands: commands.md
      - Design: design.md
      - Measured: measured.md
      - Guarantees and limits: guarantees.md
      - Layout: layout.md
  - API:
      - The math: api/math.md
      - Lift: api/lift.md
      - Env and data: api/envs.md
      - Peers: api/baselines.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
validation:
  # Pages link to the committed records beside the docs (../eval/results/...), which the site
  # does not copy: those links are for readers of the repository.
  links:
    not_found: info
    unrecognized_links: info
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            members_order: source
            show_root_heading: true
            heading_level: 2
