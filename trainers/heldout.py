"""Held-out measurement around a GRPO run: the start checkpoint picked on validation tasks, the table of the
trivial policies and the run's own checkpoints on test tasks, and the held-out reward curve with its plot.

Three disjoint task splits of one task family (``configs/eval/*.yaml`` names the family and the test tasks):

- **training**: the SFT data (``expert.generate``, task seeds ``seed * 1_000_003 + i``) and the GRPO rollouts
  (the seed streams of :mod:`trainers.rollouts`);
- **validation**: ``InitSelection.tasks`` tasks from ``InitSelection.first_task`` (default 900,000): only for
  picking the SFT checkpoint GRPO starts from;
- **test**: the eval config's ``num`` tasks from its ``first_task`` (default 0): the curve and the final table.

Every policy is scored by :func:`trainers.evaluate.evaluate` (greedy decoding for ``hf:`` checkpoints), so a row
here is the row ``python -m trainers.evaluate`` prints for the same policy and tasks. The blind control is the
same checkpoint with every image replaced by a constant grey image (``--blank-images``).

``python -m trainers.heldout --combine RUN_DIR ...`` prints the mean ± sd over several runs (training seeds).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from gizmo_gym.config import check_int, check_real
from gizmo_gym.errors import ConfigError, GizmoError
from trainers.evaluate import EvalConfig, evaluate, write_outputs

__all__ = ["InitSelection", "ROWS", "score", "sft_checkpoints", "select_start", "select_start_once", "bisect_segment",
           "interpolate_checkpoints", "HeldOutCurve", "plot_curve", "table_markdown", "combine_runs", "main"]

#: The rows of the final table, in order (``start`` / ``final`` are the run's checkpoints).
ROWS = ("noop", "random", "start", "start, images blanked", "final", "final, images blanked")


@dataclass
class InitSelection:
    """How GRPO picks its start among the SFT run's checkpoints, on validation tasks (never the test tasks)."""

    target_reward: float
    """Pick the earliest checkpoint whose validation reward reaches this (the checkpoints are scored in step
    order and scoring stops there); when none does, the best one. Between the blind policy's reward and the
    expert's for a start with partial skill (something left for GRPO to add); the expert's reward picks the
    best checkpoint."""
    tasks: int = 32
    """Validation tasks."""
    first_task: int = 900_000
    """Index (generated: task seed) of the first validation task; far from the test tasks ``0 .. num - 1`` and
    from the training streams."""
    bisect_steps: int = 0
    """0: start from the checkpoint picked above. ``n > 0``: when that checkpoint ``B`` reaches the target and
    follows a checkpoint ``A`` below it, search the segment of weights ``(1 - a) * A + a * B`` by ``n`` bisection
    steps on ``a`` (validation reward below the target: search above ``a``, else below) and start from the point
    scored nearest ``target_reward`` (ties: the smaller ``a``). The skill of a small model can appear within a
    few SFT steps (docs/training.md "A skill from pixels"), so that no saved checkpoint has partial skill; a
    point between the last one without it and the first one with it does. Full-weight checkpoints only."""

    def validate(self) -> "InitSelection":
        check_real("init_select.target_reward", self.target_reward, -10.0, 10.0)
        check_int("init_select.tasks", self.tasks, 1, 100_000)
        check_int("init_select.first_task", self.first_task, 0, 2**31 - 2)
        check_int("init_select.bisect_steps", self.bisect_steps, 0, 30)
        return self


def _reward_stats(episodes: list[dict]) -> dict:
    episodes = [e for e in episodes if not e.get("transport_error")]  # a served policy's lost requests: unscored
    r = [float(e["reward"]) for e in episodes]
    n = len(r)
    mean = sum(r) / n if n else float("nan")
    sd = math.sqrt(sum((x - mean) ** 2 for x in r) / (n - 1)) if n > 1 else 0.0
    valid = sum(e["invalid_actions"] == 0 for e in episodes) / n if n else float("nan")
    return {"reward": mean, "reward_sd": sd, "sem": sd / math.sqrt(n) if n else float("nan"), "n": n,
            "valid_rate": valid, "stop_rate": sum(e["stopped"] for e in episodes) / n if n else float("nan")}


def score(cfg: EvalConfig, policy: str, *, out: str | Path | None = None, blank_images: bool = False,
          model_policy=None, progress: bool = False) -> dict:
    """Evaluate one policy on ``cfg``'s tasks; write its outputs to ``out`` (if given); return its reward stats.

    Args:
        cfg: the evaluation config (tasks, env, initializers).
        policy: a policy name (``noop``, ``random``, ``hf:DIR``, ...), or the label of ``model_policy``.
        blank_images: the blind control (every image a constant grey image).
        model_policy: an already built policy (e.g. the model being trained) to score under that label.
    """
    run = dataclasses.replace(cfg, policy=policy, blank_images=blank_images, workers=1 if model_policy is not None
                              else cfg.workers)
    result = evaluate(run, progress=progress, policy=model_policy)
    if out is not None:
        write_outputs(result, out, report=model_policy is None)
    return {"policy": result["meta"]["policy"], **_reward_stats(result["episodes"])}


def sft_checkpoints(sft_dir: str | Path) -> list[Path]:
    """The SFT run's ``checkpoint-N`` directories by step, then ``final`` (those that exist)."""
    d = Path(sft_dir)
    cks = sorted((p for p in d.glob("checkpoint-*") if p.name.split("-")[-1].isdigit()),
                 key=lambda p: int(p.name.split("-")[-1]))
    return cks + ([d / "final"] if (d / "final").is_dir() else [])


def select_start(sft_dir: str | Path, cfg: EvalConfig, sel: InitSelection,
                 work_dir: str | Path | None = None) -> tuple[Path, list[dict]]:
    """Score the SFT checkpoints in step order on the validation tasks until one reaches ``sel.target_reward``;
    return it (none reaches it: the best, the earliest of equals) and the rows of those scored. With
    ``sel.bisect_steps``, the segment before a checkpoint that reaches the target is searched
    (:func:`bisect_segment`; its points are written under ``work_dir``) and the point nearest the target is
    returned; its rows carry ``alpha``."""
    sel.validate()
    cks = sft_checkpoints(sft_dir)
    if not cks:
        raise ConfigError(f"init_select: no checkpoint-* or final/ in {sft_dir} to choose from")
    val = dataclasses.replace(cfg, num=sel.tasks, first_task=sel.first_task)
    rows = []
    for i, ck in enumerate(cks):
        row = score(val, f"hf:{ck}")
        rows.append({"checkpoint": str(ck), **row})
        print(f"== validation ({sel.tasks} tasks from {sel.first_task}): {ck.name}: reward {row['reward']:.3f}, "
              f"valid {row['valid_rate']:.2f}")
        if row["reward"] >= sel.target_reward:
            if sel.bisect_steps and i > 0 and row["reward"] > sel.target_reward:
                if work_dir is None:
                    raise ConfigError("init_select.bisect_steps: select_start needs a work_dir for the points")
                return bisect_segment(cks[i - 1], ck, rows[-2]["reward"], row["reward"], val, sel, Path(work_dir),
                                      rows)
            return ck, rows
    best = max(range(len(rows)), key=lambda i: (rows[i]["reward"], -i))
    return Path(rows[best]["checkpoint"]), rows


def interpolate_checkpoints(a: str | Path, b: str | Path, alpha: float, out: str | Path) -> Path:
    """Write the model ``(1 - alpha) * a + alpha * b`` (every floating-point tensor; the others are ``b``'s) to
    ``out`` with ``b``'s config, processor and layout files (not its optimizer or trainer state).

    Raises:
        ConfigError: ``a`` or ``b`` holds no full model weights (a LoRA adapter alone cannot be interpolated).
    """
    import shutil

    from safetensors.torch import load_file, save_file

    a, b, out = Path(a), Path(b), Path(out)
    weights = {}
    for ck in (a, b):
        files = sorted(ck.glob("model*.safetensors"))
        if not files:
            raise ConfigError(f"init_select.bisect_steps: {ck} holds no model*.safetensors (full weights needed; "
                              f"a LoRA adapter alone cannot be interpolated)")
        weights[ck] = files
    if [f.name for f in weights[a]] != [f.name for f in weights[b]]:
        raise ConfigError(f"init_select.bisect_steps: {a} and {b} hold different weight files")
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(b, out, ignore=shutil.ignore_patterns("model*.safetensors", "optimizer.pt", "scheduler.pt",
                                                          "rng_state*", "trainer_state.json", "training_args.bin"))
    for fa, fb in zip(weights[a], weights[b]):
        ta, tb = load_file(fa), load_file(fb)
        if ta.keys() != tb.keys():
            raise ConfigError(f"init_select.bisect_steps: {fa} and {fb} hold different tensors")
        mixed = {k: (ta[k].double() * (1 - alpha) + tb[k].double() * alpha).to(tb[k].dtype)
                 if tb[k].is_floating_point() else tb[k] for k in tb}
        save_file(mixed, out / fb.name, metadata={"format": "pt"})
    if (b.parent / "data_layout.json").is_file() and not (out / "data_layout.json").is_file():
        shutil.copy(b.parent / "data_layout.json", out / "data_layout.json")  # the SFT data's layout (trainers.layout)
    return out


def bisect_segment(a: Path, b: Path, reward_a: float, reward_b: float, val: EvalConfig, sel: InitSelection,
                   work_dir: Path, rows: list[dict]) -> tuple[Path, list[dict]]:
    """Bisect ``alpha`` on the segment from checkpoint ``a`` (below the target) to ``b`` (past it) for
    ``sel.bisect_steps`` steps; return the point scored nearest ``sel.target_reward`` (ties: smaller alpha; the
    ends count, with alpha 0 and 1) and ``rows`` with a row per point."""
    lo, hi = 0.0, 1.0
    points = [(0.0, reward_a, a), (1.0, reward_b, b)]
    for _ in range(sel.bisect_steps):
        mid = (lo + hi) / 2
        path = interpolate_checkpoints(a, b, mid, work_dir / f"alpha-{mid:.6f}")
        row = score(val, f"hf:{path}")
        rows.append({"checkpoint": str(path), "alpha": mid, "between": [str(a), str(b)], **row})
        print(f"== validation: {a.name} -> {b.name} at alpha {mid:.4f}: reward {row['reward']:.3f}")
        points.append((mid, row["reward"], path))
        if row["reward"] < sel.target_reward:
            lo = mid
        else:
            hi = mid
    import shutil

    _, _, path = min(points, key=lambda p: (abs(p[1] - sel.target_reward), p[0]))
    for _, _, p in points:  # keep the chosen point only (the checkpoints at the ends are not ours to remove)
        if p != path and p.parent == work_dir:
            shutil.rmtree(p, ignore_errors=True)
    return path, rows


def select_start_once(sft_dir: str | Path, cfg: EvalConfig, sel: InitSelection, record: str | Path) -> tuple[str, list]:
    """:func:`select_start` on the main process, written to ``record`` (JSON); the other processes of a
    multi-process run wait for it and read the same choice."""
    from accelerate import PartialState

    state = PartialState()
    record = Path(record)
    with state.main_process_first():
        if state.is_main_process:
            start, rows = select_start(sft_dir, cfg, sel, work_dir=record.parent / "start")
            record.parent.mkdir(parents=True, exist_ok=True)
            record.write_text(json.dumps({"start": str(start), "selection": sel.__dict__, "rows": rows}, indent=1))
        got = json.loads(record.read_text())
    return got["start"], got["rows"]


class HeldOutCurve:
    """Greedy held-out reward of the model being trained, every ``every`` GRPO iterations (and before the
    first): a ``transformers.TrainerCallback`` built by :meth:`callback`."""

    def __init__(self, cfg: EvalConfig, processor, steps_per_iteration: int, every: int, max_new_tokens: int):
        self.cfg, self.processor = cfg, processor
        self.steps_per_iteration, self.every, self.max_new_tokens = steps_per_iteration, every, max_new_tokens
        self.points: list[dict] = []

    def measure(self, model, iteration: int) -> dict:
        from trainers.policies import VLMPolicy

        was_training = model.training
        model.eval()
        try:
            row = score(self.cfg, "hf:<training>", model_policy=VLMPolicy(model, self.processor,
                                                                         max_new_tokens=self.max_new_tokens))
        finally:
            model.train(was_training)
        point = {"iteration": iteration, **row}
        self.points.append(point)
        print(f"== held-out ({row['n']} tasks) after iteration {iteration}: reward {row['reward']:.3f}")
        return point

    def callback(self):
        from transformers import TrainerCallback

        curve = self

        class _Callback(TrainerCallback):
            def on_train_begin(self, args, state, control, model=None, **kw):
                if state.is_world_process_zero and not curve.points and state.global_step == 0:
                    curve.measure(model, 0)

            def on_step_end(self, args, state, control, model=None, **kw):
                if state.is_world_process_zero and state.global_step % curve.steps_per_iteration == 0:
                    it = state.global_step // curve.steps_per_iteration
                    if it % curve.every == 0 or state.global_step >= state.max_steps:
                        curve.measure(model, it)

        return _Callback()


def plot_curve(points: list[dict], baselines: dict[str, float], path: str | Path, title: str) -> Path:
    """PNG of held-out reward per iteration (± s.e.m.), with the baselines as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    xs = [p["iteration"] for p in points]
    ys = [p["reward"] for p in points]
    ax.errorbar(xs, ys, yerr=[p["sem"] for p in points], marker="o", capsize=3, label="GRPO policy (greedy)")
    styles = iter(["--", ":", "-.", (0, (5, 1)), (0, (1, 3))])
    same: dict[float, list[str]] = {}  # baselines at one value share a line and a label
    for name, value in baselines.items():
        same.setdefault(round(float(value), 6), []).append(name)
    for value, names in same.items():
        name = ", ".join(names)
        ax.axhline(value, linestyle=next(styles, "--"), color="gray", linewidth=1)
        ax.annotate(f"{name} {value:.2f}", (xs[0] if xs else 0, value), fontsize=8, color="dimgray",
                    xytext=(3, 2), textcoords="offset points", ha="left")  # left: clear of the legend
    ax.set_xlabel("GRPO iteration")
    ax.set_ylabel("held-out mean reward")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def table_markdown(rows: list[dict]) -> str:
    """The held-out table: one row per policy (reward mean ± sd over tasks, valid and stop rates)."""
    lines = ["| policy | held-out reward | ± sd | valid | stop | tasks |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['name']} (`{r['policy']}`) | {r['reward']:.3f} | {r['reward_sd']:.3f} | "
                     f"{100 * r['valid_rate']:.0f}% | {100 * r['stop_rate']:.0f}% | {r['n']} |")
    return "\n".join(lines)


def combine_runs(run_dirs: list[str | Path]) -> tuple[str, dict]:
    """Mean ± sd over runs (e.g. training seeds) of each row of their ``heldout/table.json``, and the GRPO gain."""
    tables = []
    for d in run_dirs:
        p = Path(d) / "heldout" / "table.json"
        try:
            tables.append(json.loads(p.read_text()))
        except (OSError, ValueError) as e:
            raise ConfigError(f"combine: {p}: missing or not valid JSON ({type(e).__name__}); is {d} the output_dir "
                              f"of a GRPO run with eval_config?") from None
    names = [r["name"] for r in tables[0]["rows"]]
    stats = {}
    for name in names + ["final - start", "final - noop", "final - blanked"]:
        vals = []
        for t in tables:
            by = {r["name"]: r["reward"] for r in t["rows"]}
            if name == "final - start":
                vals.append(by["final"] - by["start"])
            elif name == "final - noop":
                vals.append(by["final"] - by["noop"])
            elif name == "final - blanked":
                vals.append(by["final"] - by["final, images blanked"])
            else:
                vals.append(by[name])
        m = sum(vals) / len(vals)
        sd = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
        stats[name] = {"mean": m, "sd": sd, "runs": vals}
    lines = [f"Held-out reward over {len(tables)} run(s): mean ± sd (per run)", "",
             "| row | mean ± sd | runs |", "|---|---|---|"]
    for name, s in stats.items():
        lines.append(f"| {name} | {s['mean']:.3f} ± {s['sd']:.3f} | {', '.join(f'{v:.3f}' for v in s['runs'])} |")
    return "\n".join(lines), stats


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainers.heldout",
                                description="Mean ± sd of the held-out tables of several GRPO runs")
    p.add_argument("--combine", nargs="+", required=True, help="output_dir of each run (its heldout/table.json)")
    p.add_argument("--out", default=None, help="also write the Markdown table (and a .json beside it) here")
    a = p.parse_args(argv)
    try:
        text, stats = combine_runs(a.combine)
    except (GizmoError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text + "\n")
        Path(a.out).with_suffix(".json").write_text(json.dumps({"runs": a.combine, "rows": stats}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
