"""Training recipes: ``python -m recipes.vlearn.train`` and ``python -m recipes.sac.train``.

Both run the one harness in :mod:`recipes.common`; they differ only in the loss.
"""
