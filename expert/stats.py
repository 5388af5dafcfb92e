"""Statistics of a generated conversation set, for its dataset card.

    python -m expert.stats OUT [--markdown]

Turns per trajectory, action-type mix, permutation rate, injection rate and kinds, final-state
metrics (per initializer), and the generator's throughput from ``OUT/manifest.json``.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

from gizmo_gym.actions import parse_action


def summarize(ds) -> dict:
    """The card's numbers from a loaded set (``expert.generate.load_conversations``)."""
    turns, kinds, names = [], collections.Counter(), collections.Counter()
    n_inj_traj, n_perm_traj, n_assistant, n_injected = 0, 0, 0, 0
    final = collections.defaultdict(list)
    rows = ds.remove_columns(["images", "messages"]) if "images" in ds.column_names else ds
    for r in rows:
        acts = [parse_action(a).name for a in r["actions"]]
        names.update(acts)
        turns.append(len(acts))
        n_assistant += len(acts)
        inj = json.loads(r["injections"])
        n_injected += len(inj)
        n_inj_traj += bool(inj)
        n_perm_traj += "permute_axis" in acts
        kinds.update(i["kind"] for i in inj)
        m = json.loads(r["metrics"])[-1]
        for key in ("all", r["initializer"]):
            final[key].append((m["rotation_error_deg"], m["add_sb_rel"], m["giou_3d"], r["final_reward"], r["stopped"]))
    t = np.array(turns)

    def block(v):
        a = np.array(v, dtype=float)
        return {
            "n": len(a), "rot_err_median_deg": float(np.median(a[:, 0])), "rot_err_max_deg": float(a[:, 0].max()),
            "add_sb_rel_median": float(np.median(a[:, 1])), "add_sb_at_0.05": float((a[:, 1] < 0.05).mean()),
            "rot_below_1deg": float((a[:, 0] < 1.0).mean()), "giou_median": float(np.median(a[:, 2])),
            "mean_reward": float(a[:, 3].mean()), "stop_rate": float(a[:, 4].mean()),
        }

    return {
        "conversations": len(t),
        "turns": {"mean": float(t.mean()), "min": int(t.min()), "max": int(t.max()),
                  "histogram": {int(k): int(v) for k, v in sorted(collections.Counter(turns).items())}},
        "action_mix": {k: v / n_assistant for k, v in sorted(names.items())},
        "permutation_rate": n_perm_traj / len(t),
        "injection": {"per_turn": n_injected / n_assistant, "trajectories_with_injection": n_inj_traj / len(t),
                      "kinds": dict(sorted(kinds.items()))},
        "final": {k: block(v) for k, v in sorted(final.items())},
    }


def _image_size(config: dict) -> int:
    """The image size of a manifest's config (under ``env:``; at the top level in sets written before it)."""
    return config["env"]["image_size"] if "env" in config else config["image_size"]


def to_markdown(s: dict, manifest: dict | None = None) -> str:
    out = [f"- conversations: {s['conversations']}; turns per trajectory: mean {s['turns']['mean']:.2f}, "
           f"min {s['turns']['min']}, max {s['turns']['max']}; histogram {s['turns']['histogram']}",
           "- action mix (share of assistant turns): " + ", ".join(f"{k} {v:.1%}" for k, v in s["action_mix"].items()),
           f"- trajectories with a permutation: {s['permutation_rate']:.1%}",
           f"- injected turns: {s['injection']['per_turn']:.1%} of assistant turns; trajectories with an injection: "
           f"{s['injection']['trajectories_with_injection']:.1%}; kinds: {s['injection']['kinds']}", "",
           "| initializer | n | rot. err. median (°) | rot. err. max (°) | rot < 1° | ADD-SB@0.05 | ADD-SB/diam. median | GIoU median | mean reward | stop rate |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for k, b in s["final"].items():
        out.append(f"| {k} | {b['n']} | {b['rot_err_median_deg']:.4f} | {b['rot_err_max_deg']:.4f} | {b['rot_below_1deg']:.1%} | "
                   f"{b['add_sb_at_0.05']:.1%} | {b['add_sb_rel_median']:.5f} | {b['giou_median']:.4f} | {b['mean_reward']:.3f} | {b['stop_rate']:.1%} |")
    if manifest:
        w = manifest.get("worker_seconds", {})
        tot = sum(w.values()) or 1.0
        out += ["", f"- throughput: {manifest.get('conversations_per_minute') or 0:.1f} conversations/min "
                f"({manifest['config']['workers']} workers, {_image_size(manifest['config'])} px); worker time: "
                + ", ".join(f"{k} {v / tot:.0%}" for k, v in w.items())]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m expert.stats")
    ap.add_argument("out")
    ap.add_argument("--markdown", action="store_true")
    a = ap.parse_args(argv)
    from expert.dataset import load_conversations

    s = summarize(load_conversations(a.out))
    man_path = Path(a.out) / "manifest.json"
    man = json.loads(man_path.read_text()) if man_path.exists() else None
    print(to_markdown(s, man) if a.markdown else json.dumps(s, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
