"""The HTML report of one evaluation run (``DIR/report.html`` + ``DIR/report_files/``).

``write_report`` writes: the results table; plots (inline SVG, no plotting library) of the distribution
of ADD-SB / diameter, rotation error and 3D IoU before and after refinement, and of the median error
after each turn; and, for a sample of episodes, every turn's observation images, the action sent and the
metrics it led to. The sampled episodes are re-rendered at full size by replaying their recorded action
texts (:class:`trainers.policies.ScriptedPolicy`) in a fresh env, so the run itself may use small images.
For a served policy (records with ``turn_log``) each turn also shows the raw reply, its token usage, latency
and attempts, the header the run's request totals, and a table lists the transport failures (not scored).
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from trainers.episodes import TaskSource, run_episode
from trainers.tables import COLUMNS, HARD_COLUMNS, format_html, html_table, scored_episodes

__all__ = ["write_report", "svg_cdf", "svg_lines", "sample_episodes"]

_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf")


def _axes(w, h, x0, x1, y0, y1, xlabel, ylabel, pad=40):
    def X(v):
        return pad + (v - x0) / max(x1 - x0, 1e-12) * (w - pad - 10)

    def Y(v):
        return h - pad + (y0 - v) / max(y1 - y0, 1e-12) * (h - pad - 10)

    parts = [f'<rect x="{pad}" y="10" width="{w - pad - 10}" height="{h - pad - 10}" fill="none" stroke="#999"/>']
    for t in np.linspace(x0, x1, 5):
        parts.append(f'<text x="{X(t):.1f}" y="{h - pad + 14}" font-size="10" text-anchor="middle">{t:.3g}</text>')
    for t in np.linspace(y0, y1, 5):
        parts.append(f'<text x="{pad - 4}" y="{Y(t) + 3:.1f}" font-size="10" text-anchor="end">{t:.3g}</text>')
    parts.append(f'<text x="{(w + pad) / 2}" y="{h - 6}" font-size="11" text-anchor="middle">{html.escape(xlabel)}</text>')
    parts.append(f'<text x="12" y="{h / 2}" font-size="11" text-anchor="middle" transform="rotate(-90 12 {h / 2})">{html.escape(ylabel)}</text>')
    return X, Y, parts


def _legend(names, w):
    return [f'<text x="{w - 12}" y="{24 + 13 * i}" font-size="10" text-anchor="end" fill="{_COLORS[i % len(_COLORS)]}">{html.escape(n)}</text>'
            for i, n in enumerate(names)]


def svg_cdf(series: dict[str, np.ndarray], xlabel: str, x_max: float | None = None, w: int = 360, h: int = 230) -> str:
    """Empirical cumulative distributions (fraction of episodes with value <= x) as an SVG string."""
    vals = [np.sort(np.asarray(v, float)) for v in series.values() if len(v)]
    hi = x_max if x_max is not None else (max(float(v[-1]) for v in vals) if vals else 1.0)
    X, Y, parts = _axes(w, h, 0.0, hi, 0.0, 1.0, xlabel, "fraction of episodes")
    for i, (name, v) in enumerate(series.items()):
        v = np.sort(np.clip(np.asarray(v, float), 0, hi))
        if not len(v):
            continue
        frac = np.arange(1, len(v) + 1) / len(v)
        pts = [f"{X(0):.1f},{Y(0):.1f}"] + [f"{X(a):.1f},{Y(b):.1f}" for a, b in zip(v, frac)]
        parts.append(f'<polyline fill="none" stroke="{_COLORS[i % len(_COLORS)]}" stroke-width="1.5" points="{" ".join(pts)}"/>')
    parts += _legend(list(series), w)
    return f'<svg width="{w}" height="{h}" xmlns="http://www.w3.org/2000/svg">' + "".join(parts) + "</svg>"


def svg_lines(series: dict[str, np.ndarray], xlabel: str, ylabel: str, w: int = 360, h: int = 230) -> str:
    """Line plot of ``series`` (y values at x = 0, 1, 2, ...) as an SVG string."""
    n = max((len(v) for v in series.values()), default=1)
    ys = np.concatenate([np.asarray(v, float) for v in series.values()]) if series else np.zeros(1)
    X, Y, parts = _axes(w, h, 0, max(n - 1, 1), 0.0, float(ys.max()) * 1.05 if ys.size and ys.max() > 0 else 1.0, xlabel, ylabel)
    for i, (name, v) in enumerate(series.items()):
        pts = " ".join(f"{X(t):.1f},{Y(float(y)):.1f}" for t, y in enumerate(v))
        parts.append(f'<polyline fill="none" stroke="{_COLORS[i % len(_COLORS)]}" stroke-width="1.5" points="{pts}"/>')
    parts += _legend(list(series), w)
    return f'<svg width="{w}" height="{h}" xmlns="http://www.w3.org/2000/svg">' + "".join(parts) + "</svg>"


def _per_turn(eps: list[dict], key: str, max_turns: int) -> np.ndarray:
    """Median of ``key`` after each turn (turn 0 = initial); a finished episode keeps its final value."""
    grid = np.empty((len(eps), max_turns + 1))
    for i, e in enumerate(eps):
        seq = [e["initial_metrics"][key]] + [m[key] for m in e["turn_metrics"]]
        grid[i, : len(seq)] = seq
        grid[i, len(seq):] = seq[-1]
    return np.median(grid, axis=0)


def sample_episodes(episodes: list[dict], n: int) -> list[int]:
    """Indices of ``n`` episodes spread over initializers and over the final ADD-SB range (deterministic)."""
    if n <= 0 or not episodes:
        return []
    inits = list(dict.fromkeys(e["initializer"] for e in episodes))
    per = max(1, -(-n // len(inits)))
    picked: list[int] = []
    for name in inits:
        idx = [i for i, e in enumerate(episodes) if e["initializer"] == name]
        idx.sort(key=lambda i: (episodes[i]["final_metrics"]["add_sb_rel"], i))
        take = np.unique(np.linspace(0, len(idx) - 1, min(per, len(idx))).round().astype(int))
        picked += [idx[t] for t in take]
    return picked[:n]


def _composite(obs: dict) -> np.ndarray:
    from gizmo_gym.conversation import observation_images
    from gizmo_gym.render.tiling import tile_images

    return tile_images(observation_images(obs), per_row=4, fill=255)


def _fmt_metrics(m: dict) -> str:
    return (f"ADD-SB {1000 * m['add_sb_m']:.1f} mm ({m['add_sb_rel']:.3f} diam) · IoU {m['iou_3d']:.3f} · "
            f"GIoU {m['giou_3d']:.3f} · rot {m['rotation_error_deg']:.1f}°")


def _fmt_turn(t: dict) -> str:
    """A served turn's reply line: tokens, latency, attempts, finish reason."""
    def n(v):
        return "?" if v is None else str(v)

    bad = " · <b>no reply text (malformed)</b>" if t.get("malformed") else ""
    return (f"reply: {n(t.get('prompt_tokens'))} prompt + {n(t.get('completion_tokens'))} completion tokens · "
            f"{t['latency_s']:.2f} s · {t['attempts']} attempt(s) · finish {html.escape(str(t.get('finish_reason')))}{bad}")


def _served_header(meta: dict) -> str:
    s = meta.get("served")
    parts = []
    if s:
        parts.append(f"Served model: {s['requests']} requests ({s['retries']} retries), "
                     f"{s['prompt_tokens'] if s['prompt_tokens'] is not None else '?'} prompt + "
                     f"{s['completion_tokens'] if s['completion_tokens'] is not None else '?'} completion tokens, mean latency "
                     + (f"{s['mean_latency_s']:.2f} s" if s.get("mean_latency_s") is not None else "–")
                     + f", {s['malformed_replies']} malformed repl{'y' if s['malformed_replies'] == 1 else 'ies'}; "
                     f"concurrency {meta['config'].get('served', {}).get('concurrency', 1)}.")
    if meta.get("transport_failures"):
        parts.append(f"{meta['transport_failures']} episode(s) got no answer from the server (transport failures, listed "
                     "below): not scored, left out of the table and plots.")
    return f"<p>{html.escape(' '.join(parts))}</p>" if parts else ""


def _failures_table(failed: list[dict]) -> str:
    body = [([e["task_id"], e["initializer"], str(e["turns"]), e["transport_error"]], None) for e in failed]
    return f"<h2>Transport failures ({len(failed)}, not scored)</h2>" + html_table(
        ["task", "initializer", "turns answered", "error"], body)


def _render_samples(out: Path, meta: dict, episodes: list[dict], picks: list[int]) -> list[str]:
    from PIL import Image

    from gizmo_gym.env_config import EnvConfig, make_env
    from gizmo_gym.pose import PoseState
    from trainers.policies import ScriptedPolicy

    cfg = meta["config"]
    source = TaskSource(cfg["tasks"], cfg["real"], cfg["num"], cfg["seed"], cfg.get("first_task", 0))
    env = make_env(EnvConfig(**cfg["env"]), image_size=cfg["report_image_size"])
    files = out / "report_files"
    files.mkdir(exist_ok=True)
    sections = []
    try:
        for p in picks:
            e = episodes[p]
            task = source[e["index"]]
            rep = run_episode(env, ScriptedPolicy(e["actions"]), task, PoseState.from_dict(e["initial_pose"]),
                              e["initializer"], e["seed"], record_observations=True)
            same = np.allclose(rep["final_pose"]["center"], e["final_pose"]["center"], atol=1e-9)
            parts = [f"<h3>{html.escape(e['task_id'])} · {html.escape(e['category'])} · initializer {html.escape(e['initializer'])}</h3>",
                     f"<p>dataset {html.escape(e['dataset'])}, asset {html.escape(e['mismatch'])}, "
                     f"{'symmetric' if e['symmetric'] else 'asymmetric'}; {e['turns']} turn(s), reward {e['reward']:.3f}, "
                     f"{'stopped' if e['stopped'] else 'did not stop'}{'' if same else ' (replay differs from the run!)'}.</p>",
                     f"<p class='m'>initial: {_fmt_metrics(e['initial_metrics'])}</p>"]
            for t, obs in enumerate(rep["observations"]):
                name = f"ep{p:04d}_t{t:02d}.jpg"
                Image.fromarray(_composite(obs)).save(files / name, quality=85)
                caption = "final observation" if t == len(rep["actions"]) else f"turn {t + 1}: observation, then action"
                parts.append(f"<div class='turn'><p>{caption}</p><img src='report_files/{name}' loading='lazy'>")
                if t < len(rep["actions"]):
                    a = e["action_info"][t]
                    bad = "" if a["valid"] else f" <b>invalid: {html.escape(str(a['reason']))}</b>"
                    served = (f"<p class='m'>{_fmt_turn(e['turn_log'][t])}</p>" if t < len(e.get("turn_log", ())) else "")
                    parts.append(f"<pre>{html.escape(e['actions'][t])}</pre>{bad}{served}<p class='m'>→ {_fmt_metrics(e['turn_metrics'][t])}</p>")
                parts.append("</div>")
            sections.append("\n".join(parts))
    finally:
        env.close()
    return sections


def write_report(out: str | Path, meta: dict, rows: dict, episodes: list[dict]) -> Path:
    """Write ``out/report.html`` (and the sample episodes' images under ``out/report_files/``).

    ``meta`` is the run's (``results.json``): ``meta["config"]`` is ``asdict`` of its ``EvalConfig``.
    """
    out = Path(out)
    cfg, env = meta["config"], meta["config"]["env"]
    failed = [e for e in episodes if "transport_error" in e]
    episodes = scored_episodes(episodes)
    columns = HARD_COLUMNS if meta.get("hard") else COLUMNS
    inits = list(rows)
    plots = []
    for key, label, x_max in (("add_sb_rel", "ADD-SB / diameter", 0.5), ("rotation_error_deg", "rotation error (°)", 180.0),
                              ("iou_3d", "3D IoU", 1.0)):
        series = {}
        for name in inits:
            eps = [e for e in episodes if e["initializer"] == name]
            series[f"{name} before"] = np.array([e["initial_metrics"][key] for e in eps])
            series[f"{name} after"] = np.array([e["final_metrics"][key] for e in eps])
        plots.append(svg_cdf(series, label, x_max=x_max))
    for key, label in (("add_sb_rel", "median ADD-SB / diameter"), ("rotation_error_deg", "median rotation error (°)")):
        series = {name: _per_turn([e for e in episodes if e["initializer"] == name], key, env["max_turns"]) for name in inits}
        plots.append(svg_lines(series, "turn", label))
    picks = sample_episodes(episodes, cfg.get("report_samples", 6))
    samples = _render_samples(out, meta, episodes, picks) if picks else []
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>GizmoAct evaluation: {html.escape(meta['policy'])}</title>
<style>body{{font-family:sans-serif;margin:20px;max-width:1900px}} table{{border-collapse:collapse;font-size:13px}}
td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}} tr.after{{background:#eef5ff}} .plots svg{{margin:4px}}
.turn{{border-top:1px solid #ddd;margin:6px 0}} .turn img{{max-width:100%}} pre{{background:#f6f6f6;padding:4px;white-space:pre-wrap}}
.m{{color:#333;font-size:13px}}</style></head><body>
<h1>Policy <code>{html.escape(meta['policy'])}</code> on {html.escape(meta['tasks'])}</h1>
<p>{meta['num_tasks']} tasks, {meta['num_episodes']} episodes{', hard subset' if meta.get('hard') else ''}; max {env['max_turns']} turns,
{env['num_views']} view(s), invalid actions: {html.escape(env['invalid_action'])}; {meta['wall_s']:.1f} s with {meta['workers']} worker(s).
ADD-SB compares the asset at the final pose with the same asset at the target (m); @k = ADD-SB below k × diameter;
rotation error and Rot@5° on asymmetric objects; invalid = invalid actions / actions.</p>
{_served_header(meta)}
<h2>Results</h2>
{format_html(rows, meta['policy'], columns)}
<h2>Error distributions (before / after refinement) and error vs turn</h2>
<div class="plots">{''.join(plots)}</div>
<h2>Sample episodes ({len(samples)})</h2>
<p>Re-rendered at {cfg['report_image_size']} px by replaying the recorded actions; each turn shows the observation
the policy saw, the action it sent (a served model's raw reply, with its tokens, latency and attempts), and the
metrics after the action.</p>
{''.join(f'<section>{s}</section>' for s in samples)}
{_failures_table(failed) if failed else ''}
</body></html>"""
    path = out / "report.html"
    path.write_text(page)
    return path
