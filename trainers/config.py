"""Typed run configs from YAML (re-exported from :mod:`gizmo_gym.config`, the one implementation)."""

from gizmo_gym.config import ConfigError, from_dict, load_config, to_dict

__all__ = ["ConfigError", "from_dict", "load_config", "to_dict"]
