site_name: sb3-lorasa
site_description: LoRASA (Low-Rank Agent-Specific Adaptation) for multi-agent RL on Stable-Baselines3
docs_dir: docs
theme:
  name: material

# docs/generated/ holds fragments that pages include with `--8<-- "docs/generated/<name>.md"`;
# docs/generate.py writes them and docs/flags.md. docs/benchmarks/ holds the tables and figures that
# benchmarks/reproduce.py writes: pages link to them, the nav does not list them.
exclude_docs: |
  generated/
  generate.py
  __pycache__/
not_in_nav: |
  benchmarks/

# Broken links and anchors fail `mkdocs build --strict`.
validation:
  links:
    anchors: warn

markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - pymdownx.superfences
  - pymdownx.highlight

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Algorithms:
      - MAPPO: algorithms/mappo.md
      - A2PO: algorithms/a2po.md
  - Flag reference: flags.md
  - Library: library.md
  - Transfer across maps: transfer.md
  - Environments:
      - MaMuJoCo: envs/mamujoco.md
      - Combat maps: envs/combat.md
      - Custom environments: envs/custom.md
  - Reproducing the paper:
      - Reproducing the paper: reproducing.md
      - On a Slurm cluster: cluster.md
  - Results:
      - Results: results.md
      - Phase 2: phase2.md
      - Benchmarks: benchmarks.md
  - Faults: faults.md
  - History: history.md
  - Development: development.md
