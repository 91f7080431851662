# pre-commit hooks: the same checks as `make lint`, run from the project's own venv
# (make install first), so no hook repository is fetched.
#   .venv/bin/pip install pre-commit && .venv/bin/pre-commit install
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types: [python]
      - id: lint-imports
        name: import contracts
        entry: .venv/bin/lint-imports --no-cache
        language: system
        pass_filenames: false
        types: [python]
      - id: mypy
        name: mypy core (baseline in the Makefile)
        entry: make mypy
        language: system
        pass_filenames: false
        types: [python]
