site_name: sb3-speq
site_description: SPEQ (Offline Stabilization Phases for Efficient Q-Learning) for Stable-Baselines3
repo_name: sb3-speq
docs_dir: docs
nav:
  - Home: index.md
  - SPEQ: speq.md
  - Adaptive stabilization: adaptive.md
  - RL Zoo and Optuna: zoo.md
  - Performance: performance.md
  - Reproducing the paper: results.md
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
