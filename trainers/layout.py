"""One observation layout from data to RL: what SFT records about its data, and GRPO's check of its start.

The *layout* of an env config (:meth:`gizmo_gym.env_config.EnvConfig.layout`) is every option that decides what a
policy sees and how its conversation reads: views, orthographic axes, image size, overlay and cloud options,
system prompt, image history, turn budget. ``expert.generate`` writes it into the data set's ``manifest.json``;
``trainers.sft`` copies the layout of its data into ``output_dir/data_layout.json`` (beside its checkpoints) and
``final/``; ``trainers.grpo`` refuses to start from a checkpoint whose data had another layout than its rollout
env (``allow_layout_mismatch: true`` overrides with a warning): a policy would otherwise start RL on
observations it never saw.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from gizmo_gym.env_config import EnvConfig
from gizmo_gym.errors import ConfigError

__all__ = ["LAYOUT_FILE", "data_layout", "write_data_layout", "read_start_layout", "check_start_layout",
           "layout_diff"]

LAYOUT_FILE = "data_layout.json"


def data_layout(sft_cfg) -> tuple[dict | None, str]:
    """``(layout, where from)`` of an SFT run's data: its ``expert.generate`` manifest, else the scripted
    warm-up's env; ``(None, why)`` when unknown (a ``datasets`` directory without a manifest)."""
    from gizmo_gym.config import from_dict

    man_path = Path(sft_cfg.dataset) / "manifest.json"
    if man_path.is_file():
        from expert.manifest import read_manifest

        man = read_manifest(sft_cfg.dataset)
        if isinstance(man.get("layout"), dict):
            return man["layout"], str(man_path)
        env = man.get("fingerprint", {}).get("config", {}).get("env")
        if isinstance(env, dict):
            return from_dict(EnvConfig, env).layout(), str(man_path)
    if getattr(sft_cfg, "scripted_warmup", None) is not None:
        return sft_cfg.scripted_warmup.env.layout(), "scripted_warmup.env"
    return None, f"{sft_cfg.dataset} has no expert.generate manifest"


def write_data_layout(sft_cfg, directory: str | Path) -> Path:
    """Write the data's layout to ``directory/data_layout.json`` (``layout`` null when unknown)."""
    layout, source = data_layout(sft_cfg)
    path = Path(directory) / LAYOUT_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"layout": layout, "source": source, "dataset": str(sft_cfg.dataset)}, indent=1))
    return path


def read_start_layout(start: str | Path) -> tuple[dict | None, Path | None]:
    """The layout recorded for checkpoint ``start`` (its own ``data_layout.json``, else its SFT run's, one
    level up), or ``(None, None)``."""
    for d in (Path(start), Path(start).parent):
        p = d / LAYOUT_FILE
        if p.is_file():
            try:
                return json.loads(p.read_text()).get("layout"), p
            except (OSError, ValueError) as e:
                raise ConfigError(f"{p}: not valid JSON ({type(e).__name__})") from None
    return None, None


def layout_diff(a: dict, b: dict) -> list[str]:
    """``"env.<option>: a vs b"`` for every layout option where ``a`` and ``b`` differ."""
    return [f"env.{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def check_start_layout(env: EnvConfig, start: str | Path, allow_mismatch: bool = False) -> dict | None:
    """Refuse (``ConfigError``) a GRPO start checkpoint whose SFT data showed another layout than ``env``;
    with ``allow_mismatch`` warn instead. A start with no recorded layout (a hub model, a tiny random-init
    model) passes. Returns the recorded layout."""
    layout, path = read_start_layout(start)
    if layout is None:
        return None
    diff = layout_diff(layout, env.layout())
    if diff:
        msg = (f"{start}: its SFT data ({path}) used another observation layout than the rollout env ("
               + "; ".join(d.replace(" vs ", " (data) vs ") + " (env)" for d in diff)
               + "); make them agree or set allow_layout_mismatch: true")
        if not allow_mismatch:
            raise ConfigError(msg)
        warnings.warn(msg, stacklevel=2)
    return layout
