"""softfuse's services: one process each, ``python -m services.<name>``.

They never import each other; they share only ``schemas``, ``model``, ``drivers`` and
``services.runtime``.
"""
