"""Trainers and evaluation of GizmoAct policies (TRL + PEFT). Imports ``gizmo_gym`` and ``expert``; nothing heavy
is imported with the package.

Training:
    ``sft`` (``python -m trainers.sft``), ``grpo`` (``python -m trainers.grpo``, the driver), ``grpo_trainer``
    (``GRPORunConfig`` and the TRL trainer subclass), ``rollouts`` (multi-turn rollouts, dynamic sampling, the task
    seed streams), ``generation`` (one assistant turn from token ids and images), ``recipe`` (the RL recipe as pure
    functions), ``common`` (what SFT and GRPO share: LoRA, ``--set``, checkpoints, resume), ``chat`` (the chat
    template with per-turn loss masking), ``models`` (load any image-text-to-text checkpoint), ``tiny`` (a tiny
    offline Qwen2.5-VL for tests and the CPU demo), ``warmup`` (scripted warm-up episodes for the demo).
Evaluation:
    ``evaluate`` (``python -m trainers.evaluate``), ``episodes`` (task sources, initial poses, the episode loop),
    ``tables`` (results tables), ``report`` (the HTML report), ``policies`` (the one policy interface and the VLM
    policy), ``baselines`` (noop, random, expert), ``icp`` (the scaled-ICP baseline).
``config`` re-exports the one typed YAML loader of ``gizmo_gym.config``.
"""
