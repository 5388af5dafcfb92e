"""The upstream adapter of GizmoAct (paper Sec. 2.2, 2.4): capture -> scene graph -> assets -> placed scene.

Modules: ``capture`` (posed RGB-D container, 7-Scenes loader), ``keyframes`` (Eq. 1, uniform baseline,
coverage), ``detectors`` / ``parse`` / ``relations`` / ``scene_graph`` (discovery, grouping, consolidation,
relations, evidence bundles), ``generate`` (asset generators), ``bridge`` (evidence bundle -> GizmoAct task),
``compose`` (glTF scene with the graph), ``scene_metrics``, ``synthetic`` (captures with ground truth),
``config`` (typed driver config), ``run`` (``python -m upstream.run``). The results tables come from
``benchmarks/upstream_keyframes.py`` and ``benchmarks/upstream_synthetic.py``. Built on ``gizmo_gym`` (tasks, scene
simulator, env, config loader) and ``trainers`` (the evaluation episode loop); nothing imports this package.
"""
