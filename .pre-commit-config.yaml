# Checks run before each commit (`pre-commit install` once per clone; CONTRIBUTING.md).
# The hooks use the tools of the project's own environment (`pip install -e ".[test]"`), so
# their versions and configuration are those of pyproject.toml and of .ci/run.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff (lint and import order, [tool.ruff] in pyproject.toml)
        entry: ruff check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy ([tool.mypy] in pyproject.toml)
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
      - id: import-linter
        name: layering (import-linter contracts in pyproject.toml)
        entry: lint-imports --no-cache
        language: system
        types: [python]
        pass_filenames: false
