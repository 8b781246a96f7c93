# pre-commit (https://pre-commit.com): `pip install pre-commit && pre-commit install` once, then every commit
# runs these on the staged files. Local hooks use the project's own .venv (scripts/setup.sh), so no hook
# repository has to be fetched and the versions are the ones the project pins.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format
        language: system
        types: [python]
      - id: mypy
        name: mypy (strict, whole tree)
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types: [python]
      - id: hadolint
        name: hadolint
        entry: .venv/bin/hadolint
        language: system
        files: ^docker/.*\.Dockerfile$
