# Hooks run from the development environment (`pip install -e ".[dev]"`): no network needed.
# Install once with `pre-commit install`; run on everything with `pre-commit run --all-files`.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff (lint)
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format (check only)
        entry: ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy (public API)
        entry: mypy
        language: system
        pass_filenames: false
        types_or: [python, pyi]
