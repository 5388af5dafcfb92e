"""Trainers for GizmoAct policies (TRL + PEFT).

Modules: ``sft`` (``python -m trainers.sft``), ``grpo`` (``python -m trainers.grpo``: multi-turn GRPO in
``GizmoPlacement-v0``), ``recipe`` (the RL recipe as pure functions), ``policies`` (the one policy interface and
the VLM policy), ``models`` (load any image-text-to-text checkpoint), ``chat`` (the chat template with
per-turn loss masking), ``tiny`` (a tiny offline Qwen2.5-VL for tests and the CPU demo), ``warmup`` (scripted
warm-up episodes for the demo), ``config`` (typed YAML configs). Importing this package imports nothing heavy.
"""
