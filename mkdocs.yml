site_name: Hybrid-depth
site_description: >-
  CLIP and DINOv2 features under coarse-to-fine language guidance for self-supervised monocular
  depth (ICCV 2025), as a plug-in encoder for Monodepth2, ManyDepth, Mono-ViFI and BEVDet.
docs_dir: docs
exclude_docs: |
  hooks.py
  __pycache__/
hooks:
  - docs/hooks.py
strict: true
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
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
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
nav:
  - Home: index.md
  - Getting started:
      - Installation: installation.md
      - Quick start: quickstart.md
      - Datasets: datasets.md
      - The procedural world: world.md
      - World-pretrained towers: towers.md
  - Training:
      - Training and scale: training.md
      - Configuration: configuration.md
      - Presets: presets.md
  - Hosts:
      - Stage 1 (coarse depth sensing): hosts/stage1.md
      - Monodepth2 w/ Hybrid-depth: hosts/hybrid-depth.md
      - ManyDepth w/ Hybrid-depth: hosts/manydepth.md
      - Mono-ViFI w/ Hybrid-depth: hosts/mono-vifi.md
      - BEV detection: hosts/bev.md
  - Use:
      - Inference and export: inference.md
      - Model zoo: model-zoo.md
      - Evaluation: evaluation.md
      - Errors: errors.md
  - The paper and the authors' code: authors.md
  - Results:
      - Experiments: experiments.md
      - Performance: performance.md
  - Development: development.md
  - API:
      - Inference: api/inference.md
      - Models: api/models.md
      - Configuration: api/config.md
      - Data: api/data.md
      - Losses and geometry: api/losses.md
      - Evaluation: api/eval.md
