"""Adapters of ``GizmoPlacement-v0`` to other RL frameworks' environment APIs, one module per framework.

Each module imports its framework when it is imported itself (never from ``import gizmo_gym``), and the
framework comes with an optional extra of the package: ``gizmo_gym.integrations.skyrl`` needs
``pip install 'gizmo-gym[skyrl]'``.
"""
