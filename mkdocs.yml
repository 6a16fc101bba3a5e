site_name: geowizard-recon
site_description: Single-image 3D reconstruction from GeoWizard's depth and normal cues
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Install: install.md
  - Workflows:
      - "Photo to mesh: recon-mesh": mesh.md
      - "GeoWizard predictions": predict.md
      - "Cues for NeRF/SDF pipelines": cues.md
      - "Many images and Ray": batch.md
      - "The web page: recon-app": app.md
      - "Benchmarks: recon-eval": evaluation.md
      - "Training and fine-tuning": training.md
      - "The library": library.md
      - Notebooks: notebooks.md
  - Conventions: conventions.md
  - Troubleshooting: troubleshooting.md
  - Architecture: architecture.md
  - Tests and benchmarks: development.md
  - API reference: api.md

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            heading_level: 3
            members_order: source
            filters: ["!^_"]
