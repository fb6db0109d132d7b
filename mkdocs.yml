site_name: transfusor-env
site_description: Controllable, human-like lane changes (Transfusor) for highway-env, and a cut-in benchmark
docs_dir: docs
strict: true
# included into cut_in_benchmark.md by pymdownx.snippets, not a page of its own
exclude_docs: |
  stress_test_comparison.md
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  # includes files that commands write (the main job's comparison table) verbatim
  - pymdownx.snippets:
      base_path: [docs]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true

nav:
  - Home: index.md
  - Environments: environments.md
  - The cut-in benchmark: cut_in_benchmark.md
  - Training ego policies: training.md
  - Sampler and model: sampler.md
  - Data and the synthetic corpus: data.md
  - Evaluation:
      - Results: evaluation_results.md
      - Full report (generated): evaluation.md
      - Ego policies report (generated): ego_report.md
  - Scaling out on Ray: ray.md
  - Design and layout: design.md
  - Changelog: changelog.md
  - API reference:
      - Environments: api/envs.md
      - Generation: api/generation.md
      - Data: api/data.md
      - Evaluation: api/evaluation.md
      - Agents: api/agents.md
