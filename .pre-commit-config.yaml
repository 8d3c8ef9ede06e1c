# pre-commit install   (then every commit runs these on the files it changes)
# The hooks use the project's own venv (language: system), so they check with exactly the versions
# `pip install -e ".[dev]"` installed and mypy sees torch, numpy and SB3's types.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff (lint, incl. C90 complexity)
        entry: ruff check --fix
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy --strict (delivery_env, rlhf; see pyproject.toml)
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
