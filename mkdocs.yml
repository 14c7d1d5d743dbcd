site_name: sb3-speq
site_description: SPEQ (Offline Stabilization Phases for Efficient Q-Learning) for Stable-Baselines3
repo_name: sb3-speq
docs_dir: docs
nav:
  - Home: index.md
  - SPEQ: speq.md
  - Phases: phases.md
  - Adaptive stabilization:
      - Guide: adaptive.md
      - The convergence rule's study: convergence_study.md
      - What did not work, the held-out rule: held_out_rule.md
  - RL Zoo and Optuna: zoo.md
  - Performance: performance.md
  - Reproducing the paper: results.md
  - API reference: api.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            heading_level: 3
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
