# pre-commit hooks (pip install pre-commit && pre-commit install). The hooks install their tools
# from PyPI, so they work without access to any git host.
#
# The tree is not formatted or lint-clean yet: only the hard-error lint runs on commit; the full
# lint and the formatters run on demand (`pre-commit run --hook-stage manual --all-files`) and
# move to the default stage once the tree passes them.
repos:
  - repo: local
    hooks:
      - id: ruff-errors
        name: ruff (syntax errors, undefined names)
        language: python
        additional_dependencies: ["ruff>=0.6"]
        entry: ruff check --select E9,F63,F7,F82
        types_or: [python, pyi]
      - id: ruff
        name: ruff check (configured rules)
        language: python
        additional_dependencies: ["ruff>=0.6"]
        entry: ruff check
        types_or: [python, pyi]
        stages: [manual]
      - id: ruff-format
        name: ruff format --check
        language: python
        additional_dependencies: ["ruff>=0.6"]
        entry: ruff format --check
        types_or: [python, pyi]
        stages: [manual]
      - id: clang-format
        name: clang-format --dry-run
        language: python
        additional_dependencies: ["clang-format>=18"]
        entry: clang-format --dry-run -Werror
        types_or: [c++, c]
        exclude: ^csrc/third_party/
        stages: [manual]
