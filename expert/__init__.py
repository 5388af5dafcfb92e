"""The privileged expert and its SFT conversations (imports only ``gizmo_gym``).

``policy`` (``ExpertPolicy``), ``inject`` (DART error injection), ``data_config`` (``DataConfig``),
``rollout`` (one conversation in the env), ``writer`` (Parquet shards), ``manifest`` (a set's fingerprint
and shard records), ``dataset`` (loading, preview), ``generate`` (``python -m expert.generate``), ``stats``
(the dataset card); ``python -m expert`` runs one episode and writes its frames.
"""
