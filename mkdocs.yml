site_name: sb3-speq
site_description: SPEQ (Offline Stabilization Phases for Efficient Q-Learning) for Stable-Baselines3
repo_name: sb3-speq
docs_dir: docs
nav:
  - Home: index.md
  - SPEQ: speq.md
  - Phases: phases.md
  - Adaptive stabilization: adaptive.md
  - SPEQ on CrossQ: speq_crossq.md
  - RL Zoo and Optuna: zoo.md
  - Performance: performance.md
  - Results:
      - Summary: results.md
      - Against DroQ: results/against_droq.md
      - The four environments: results/four_envs.md
      - Hopper-v5 in depth: results/hopper.md
      - Ant-v5: results/ant.md
      - Against CrossQ: results/crossq.md
      - The convergence rule: results/convergence.md
      - "What did not work: the held-out rule": results/held_out_rule.md
      - CPU scale: results/cpu_scale.md
      - The harness: results/harness.md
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
validation:
  anchors: warn
markdown_extensions:
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - tables
  - admonition
  - toc:
      permalink: true
