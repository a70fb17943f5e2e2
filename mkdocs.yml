site_name: stgpao
site_description: Predictive wavefront control in adaptive optics with spatiotemporal Gaussian-process priors
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  font: false   # no web fonts: the site builds and reads offline
  features:
    - navigation.sections
    - content.code.copy

hooks:
  - docs/hooks/stgpao_docs.py

exclude_docs: |
  hooks/
  tutorials/*.py

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: false
            members_order: source
            filters: ["!^_"]

# Pages marked (generated) are made at build time by docs/hooks/stgpao_docs.py;
# the hook fills "Tutorials" and "API reference" and adds the telemetry pages when they exist.
nav:
  - Home: index.md                      # (generated) from README.md
  - Installation and troubleshooting: install.md
  - The method: method.md
  - Command line: cli.md                # (generated) from stgpao.cli.build_parser()
  - Tutorials: []
  - Telemetry: []
  - AOT files and the RTC controller: aot.md
  - Reconstructor banks: bank.md
  - Reproduction of the paper: REPRODUCTION.md   # (generated) from REPRODUCTION.md
  - Validation: VALIDATION.md
  - Predictive controllers compared: COMPARISON.md
  - Benchmarks: benchmarks.md           # (generated) from benchmarks/README.md
  - API reference: []
