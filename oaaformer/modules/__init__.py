"""Network building blocks (docs/design.md, Package layout, lists what each subpackage holds).

Nothing is imported eagerly so that ``import oaaformer.modules`` stays cheap.
"""
