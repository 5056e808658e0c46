site_name: oed
site_description: Time-domain optimal experiment design for identifying human seated postural control, built on CasADi
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _ext/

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
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/_ext/rest_roles.py:RestRoles
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Examples: examples.md
  - User guide:
      - Model files: model-files.md
      - Writing a study: study.md
      - The seated-balance model: seated-balance.md
      - The pipeline and its guarantees: pipeline.md
      - Lab use: lab.md
  - Method:
      - The algorithm: algorithm.md
      - Noise and the prediction-error estimator: noise.md
      - Populations and lab priors: population.md
      - Priors in estimation and design: priors.md
      - Robust, sequential and population designs: robust-sequential-population.md
  - Performance: performance.md
  - Results: results.md
  - Changelog: changelog.md
  - API reference:
      - Overview: api/index.md
      - Utilities: api/utilities.md
      - oed.files: api/files.md
      - oed.model: api/model.md
      - oed.experiment: api/experiment.md
      - oed.population: api/population.md
      - oed.design: api/design.md
      - oed.identification: api/identification.md
      - oed.studies: api/studies.md
      - oed.report: api/report.md
      - oed.app: api/app.md
