"""The project's runnable recipes (not installed with the package).

``recipes/common`` is their shared glue, imported by the scripts the way TorchRL's
sota-implementations import their ``utils.py``; every script puts the repository root on
``sys.path`` first so that ``recipes.common`` resolves when it is run as a file.
"""
