# pre-commit hooks (pip install pre-commit && pre-commit install). The hooks install their tools
# from PyPI, so they work without access to any git host. They run what the lint stage of
# tools/test.sh runs, with the same pinned versions as the dev extra of pyproject.toml.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        language: python
        additional_dependencies: ["ruff==0.17.8"]
        entry: ruff check
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        language: python
        additional_dependencies: ["ruff==0.17.8"]
        entry: ruff format --check
        types_or: [python, pyi]
      - id: clang-format
        name: clang-format --dry-run
        language: python
        additional_dependencies: ["clang-format==23.1.5"]
        entry: clang-format --dry-run -Werror
        types_or: [c++, c]
        exclude: ^csrc/third_party/
