# ruff's lint and format with the ruff installed in the workspace (scripts/bootstrap --dev); the settings
# are in pyproject.toml. Install the hook once with `pre-commit install`.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types_or: [python, pyi]
