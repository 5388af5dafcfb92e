"""The upstream driver: parse -> generate -> place -> compose on a capture, scored with the scene metrics.

Usage::

    python -m upstream.run --capture synthetic:0-3 --policy expert --config configs/upstream/synthetic.yaml --out runs/up
    python -m upstream.run --capture ../shared/realdata/7scenes --policy noop --config configs/upstream/7scenes.yaml

``--capture`` is ``synthetic`` (the config's ``scenes``), ``synthetic:I`` or ``synthetic:I-J`` (inclusive), or
a folder in the 7-Scenes layout. ``--policy`` is ``expert`` (the privileged expert of ``expert.policy``; it
needs ground truth, so synthetic captures only) or ``noop`` (``<stop>{}</stop>`` at once: the assets stay at
their representative boxes).

Per scene (``run_scene``):

1. parse (``upstream.parse.parse_capture``) with the configured detector: the scene graph of evidence bundles;
2. per object node (recovered support surfaces are not objects): an asset from the configured
   ``AssetGenerator``, the node matched to a true object (Hungarian on 3D IoU, synthetic only), and a task
   from ``upstream.bridge.bundle_to_task`` (x0 = representative box, x* = the matched true box);
3. one episode per object (``run_episode``): the env from ``gizmo_gym.env_config.make_env(config.env, tasks=task)``,
   the evaluation episode loop ``trainers.evaluate.run_episode`` with the baseline policy of that name
   (``trainers.baselines``); the policy's text goes through the env's parser like any policy's; the final
   state is the placement;
4. composition (``upstream.compose``; optional snapping / separation), written as ``scene_<policy>.glb`` with
   the graph, next to the scene graph files;
5. scoring with ground truth (``score_scene``): detection mAP over 3D IoU 0.05:0.05:0.50, AP@25, AP@50 of the
   object nodes' boxes; scene Chamfer (squared, both directions summed, m^2) and F-Score at 0.1 m between
   surface samples of the composed objects and of the true objects (and ``fscore_fine`` at
   ``metrics.fine_fscore_m``, 2 cm by default, an addition; and the three again as ``*_matched`` on the
   matched pairs only, ``object_samples`` points per object, which isolates placement from detection); BBox IoU (mean axis-aligned IoU of
   matched pairs over the true objects) and object CD / F-Score (``upstream.scene_metrics.object_metrics``)
   on the final placements. A real capture without ground truth gets the graph, the scene and counts.

``--out DIR`` writes ``DIR/<capture>/{scene_graph.json,scene_graph.npz,scene_<policy>.glb}`` and ``DIR/results.json``.
Imports ``gizmo_gym`` (env, tasks, metrics), ``trainers`` (episode loop, baseline policies) and the upstream modules.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gizmo_gym.config import to_dict
from gizmo_gym.errors import GizmoError
from gizmo_gym.pose import PoseState, transform_points
from gizmo_gym.tasks.meshes import sample_surface, triangle_areas
from upstream.bridge import bundle_to_task
from upstream.capture import PosedCapture, load_7scenes
from upstream.compose import PlacedAsset, compose_scene, separate_objects, snap_to_supporters, write_gltf
from upstream.config import RunConfig, load_run_config
from upstream.detectors import GeometricDetector, OracleDetector
from upstream.errors import CaptureError
from upstream.generate import LibraryGenerator, PointCompletionGenerator, unit_box
from upstream.parse import parse_capture
from upstream.relations import SUPPORT_CUE
from upstream.scene_graph import EvidenceBundle, SceneGraph, save_scene_graph
from upstream.scene_metrics import bbox_iou, detection_metrics, match_objects, object_metrics, scene_reconstruction_metrics
from upstream.synthetic import SyntheticCapture, synthetic_capture

__all__ = ["POLICIES", "NOOP_ACTION", "SceneInput", "EpisodeResult", "load_scenes", "make_detector", "make_generator",
           "object_nodes", "match_nodes", "real_up", "build_tasks", "run_episode", "score_scene", "run_scene", "summarize", "main"]

POLICIES = ("expert", "noop")
NOOP_ACTION = "<stop>{}</stop>"  # the noop policy's one action (trainers.baselines.NoopPolicy)


@dataclass(eq=False)
class SceneInput:
    """A capture to run the loop on, with its ground truth when synthetic.

    Attributes:
        capture: the posed RGB-D sequence.
        scene_points, scene_colors: its fused cloud.
        truth: the synthetic ground truth, or None.
        dataset: ``Task.dataset`` label of its tasks.
        up: world up vector.
    """

    capture: PosedCapture
    scene_points: np.ndarray
    scene_colors: np.ndarray
    truth: SyntheticCapture | None
    dataset: str
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)


@dataclass
class EpisodeResult:
    """One placement episode: the final pose and what the env reported."""

    final: PoseState
    turns: int
    reward: float
    actions: list[str]
    initial_metrics: dict
    final_metrics: dict
    valid: bool = True
    reasons: list[str] = field(default_factory=list)


def _scene_range(spec: str) -> list[int]:
    try:
        if "-" in spec:
            a, b = (int(x) for x in spec.split("-", 1))
            return list(range(a, b + 1))
        return [int(spec)]
    except ValueError:
        raise CaptureError(f"--capture synthetic:{spec}: expected an index I or a range I-J") from None


def load_scenes(spec: str, config: RunConfig) -> list[SceneInput]:
    """The captures named by ``--capture`` (see the module docstring)."""
    if spec == "synthetic" or spec.startswith("synthetic:"):
        idx = list(config.scenes) if spec == "synthetic" else _scene_range(spec.split(":", 1)[1])
        if not idx or min(idx) < 0:
            raise CaptureError(f"--capture {spec}: no scene index >= 0")
        out = []
        for i in idx:
            t = synthetic_capture(config.synthetic, i)
            out.append(SceneInput(t.capture, t.scene_points, t.scene_colors, t, f"synthetic-{t.family}"))
        return out
    root = Path(spec)
    if not root.is_dir():
        raise CaptureError(f"--capture {spec}: neither 'synthetic[:I[-J]]' nor an existing capture folder")
    from gizmo_gym.tasks.capture import fuse_frames
    from upstream.bridge import capture_rgb

    rc = config.real
    cap = load_7scenes(root, step=rc.step, max_frames=rc.max_frames, downsample=rc.downsample, load_color=True)
    rgbs = [capture_rgb(cap, f) for f in range(len(cap))]
    pts, cols = fuse_frames(list(cap.depths), rgbs, list(cap.intrinsics), list(cap.poses), voxel_m=rc.voxel_m,
                            max_points=rc.max_points, rng=np.random.default_rng(config.seed))
    # a task built by parsing a real capture is labelled upstream:<capture name>
    return [SceneInput(cap, pts, cols, None, f"upstream:{cap.name}", real_up(root, rc.up))]


def real_up(root: Path, up=None) -> tuple[float, float, float]:
    """``up`` when given, else minus the unit vector in ``root/gravity-direction.txt``, else +z."""
    if up is not None:
        return tuple(float(x) for x in up)
    path = Path(root) / "gravity-direction.txt"
    if not path.is_file():
        return (0.0, 0.0, 1.0)
    try:
        g = np.loadtxt(path, dtype=np.float64).reshape(-1)
    except (OSError, ValueError) as err:
        raise CaptureError(f"cannot read the gravity direction from {path}: {err}") from None
    if g.shape != (3,) or not np.isfinite(g).all() or np.linalg.norm(g) < 1e-6:
        raise CaptureError(f"{path} must hold a non-zero 3-vector, got {g.tolist()}")
    return tuple(float(x) for x in -g / np.linalg.norm(g))


def make_detector(scene: SceneInput, config: RunConfig):
    """The configured detector for ``scene`` (``auto``: oracle with ground truth, geometric without)."""
    kind = config.detector.kind
    if kind == "auto":
        kind = "oracle" if scene.truth is not None else "geometric"
    if kind == "oracle":
        if scene.truth is None:
            raise CaptureError("detector.kind='oracle' needs a synthetic capture with ground truth")
        kw = dict(config.detector.oracle)
        kw.setdefault("up", scene.up)
        return OracleDetector(scene.truth.objects, scene.truth.instance_ids, **kw)
    kw = dict(config.detector.geometric)
    kw.setdefault("up", scene.up)
    return GeometricDetector(**kw)


def make_generator(config: RunConfig):
    """The configured ``AssetGenerator``."""
    g = config.generator
    if g.kind == "library":
        return LibraryGenerator(index=g.library_index)
    return PointCompletionGenerator(min_points=g.min_points)


def object_nodes(graph: SceneGraph) -> list[EvidenceBundle]:
    """The nodes that are objects (recovered support surfaces excluded)."""
    return [n for n in graph.nodes if n.cue != SUPPORT_CUE]


def match_nodes(nodes: list[EvidenceBundle], truth: SyntheticCapture | None, min_iou: float = 0.0) -> dict[int, int]:
    """node_id -> index of the true object it stands for (one-to-one, Hungarian on 3D IoU)."""
    if truth is None:
        return {}
    pairs = match_objects([n.box for n in nodes], [o.box for o in truth.objects], min_iou)
    return {nodes[i].node_id: j for i, j in pairs}


def _true_points(truth: SyntheticCapture, j: int, n: int, seed: int) -> np.ndarray:
    v, f = truth.object_meshes[j]
    return sample_surface(v, f, n, np.random.default_rng([seed, j, 7]))


def build_tasks(scene: SceneInput, graph: SceneGraph, config: RunConfig):
    """``[(node, asset, task, matched true index or None)]`` for every object node of ``graph``."""
    gen = make_generator(config)
    nodes = object_nodes(graph)
    match = match_nodes(nodes, scene.truth, config.metrics.match_min_iou)
    out = []
    for n in nodes:
        asset = gen.generate(n)
        j = match.get(n.node_id)
        target = scene.truth.objects[j].box if j is not None else None
        pts = _true_points(scene.truth, j, config.metrics.object_samples, config.metrics.seed) if j is not None else None
        prov = {"true_object": scene.truth.names[j]} if j is not None else {}
        task = bundle_to_task(n, scene.capture, asset, scene_points=scene.scene_points, scene_colors=scene.scene_colors,
                              task_id=f"{scene.capture.name}-node{n.node_id:03d}", target=target, object_points=pts,
                              dataset=scene.dataset, max_frames=config.bridge.max_frames,
                              mismatch=f"upstream-{config.generator.kind}", provenance=prov)
        out.append((n, asset, task, j))
    return out


def run_episode(task, policy: str, config: RunConfig, seed: int = 0) -> EpisodeResult:
    """One placement episode of ``task`` with ``policy`` (``"expert"`` or ``"noop"``).

    The env comes from ``gizmo_gym.env_config.make_env(config.env, tasks=task)`` (at most as many main views as
    the task has frames); the episode is the evaluation loop ``trainers.evaluate.run_episode`` from the task's
    own ``x0`` (the node's representative box), with the baseline policy of that name
    (``trainers.baselines.make_policy``; the expert reads the hidden target, the true box).
    """
    from gizmo_gym.env_config import make_env
    from trainers.baselines import make_policy
    from trainers.episodes import run_episode as evaluation_episode

    if policy not in POLICIES:
        raise CaptureError(f"--policy: expected one of {list(POLICIES)}, got {policy!r}")
    env = make_env(config.env, tasks=task, num_views=min(config.env.num_views, len(task.frames)))
    try:
        rec = evaluation_episode(env, make_policy(policy, seed=seed), task, task.initial, task.initializer, seed)
    finally:
        env.close()
    bad = [a for a in rec["action_info"] if not a["valid"]]
    return EpisodeResult(final=PoseState.from_dict(rec["final_pose"]), turns=rec["turns"], reward=rec["reward"],
                         actions=rec["actions"], initial_metrics=rec["initial_metrics"],
                         final_metrics=rec["final_metrics"], valid=not bad, reasons=[str(a["reason"]) for a in bad])


def _world_samples(asset: PlacedAsset, n: int, rng: np.random.Generator) -> np.ndarray:
    return transform_points(asset.pose, sample_surface(np.asarray(asset.mesh.vertices), np.asarray(asset.mesh.faces), n, rng))


def _area_split(total: int, areas: list[float]) -> list[int]:
    a = np.asarray(areas, float)
    counts = np.maximum(1, np.floor(total * a / a.sum()).astype(int))
    return [int(c) for c in counts]


def score_scene(truth: SyntheticCapture, nodes: list[EvidenceBundle], placed: list[PlacedAsset], config: RunConfig) -> dict:
    """All metrics of one scene against its ground truth (see the module docstring, step 5).

    Args:
        truth: the synthetic ground truth.
        nodes: the object nodes (their boxes and scores are the detections).
        placed: the final placed assets of those nodes, same order.
        config: sampling and thresholds.
    """
    m = config.metrics
    gt_boxes = [o.box for o in truth.objects]
    det = detection_metrics([n.box for n in nodes], [n.score for n in nodes], gt_boxes)
    rng = np.random.default_rng(m.seed)
    # scene surfaces: the same total sample count on both sides, spread over objects by surface area
    gt_area = [float(triangle_areas(v, f).sum()) for v, f in truth.object_meshes]
    gt_obj = [_true_points(truth, j, m.object_samples, m.seed) for j in range(len(truth.objects))]
    gt_scene = np.concatenate([sample_surface(v, f, c, rng) for (v, f), c in
                               zip(truth.object_meshes, _area_split(m.scene_samples, gt_area))])
    out = {"n_true": len(truth.objects), "n_nodes": len(nodes), **det}
    if placed:
        pr_area = [float(triangle_areas(transform_points(a.pose, np.asarray(a.mesh.vertices)), np.asarray(a.mesh.faces)).sum())
                   for a in placed]
        pr_scene = np.concatenate([_world_samples(a, c, rng) for a, c in zip(placed, _area_split(m.scene_samples, pr_area))])
        pr_obj = [_world_samples(a, m.object_samples, rng) for a in placed]
        out.update(scene_reconstruction_metrics(pr_scene, gt_scene, m.scene_fscore_m))
        out["fscore_fine"] = scene_reconstruction_metrics(pr_scene, gt_scene, m.fine_fscore_m)["fscore"]
        pairs = match_objects([a.pose for a in placed], gt_boxes, 0.0)
    else:
        out.update({"cd_m2": float("nan"), "fscore": 0.0, "fscore_fine": 0.0})
        pr_obj, pairs = [], []
    if pairs:  # placement only: the matched objects against their true objects (detection errors left out)
        pm = np.concatenate([pr_obj[i] for i, _ in pairs])
        gm = np.concatenate([gt_obj[j] for _, j in pairs])
        out["cd_m2_matched"] = scene_reconstruction_metrics(pm, gm)["cd_m2"]
        out["fscore_matched"] = scene_reconstruction_metrics(pm, gm, m.scene_fscore_m)["fscore"]
        out["fscore_fine_matched"] = scene_reconstruction_metrics(pm, gm, m.fine_fscore_m)["fscore"]
    else:
        out.update({"cd_m2_matched": float("nan"), "fscore_matched": 0.0, "fscore_fine_matched": 0.0})
    out["bbox_iou"] = bbox_iou(pr_obj, gt_obj, pairs)
    out.update(object_metrics(pr_obj, gt_obj, pairs, m.object_fscore))
    return out


def run_scene(scene: SceneInput, policy: str, config: RunConfig, *, graph: SceneGraph | None = None,
              out_dir: Path | None = None) -> dict:
    """The whole loop on one capture (module docstring); returns the scene's record (metrics, objects, timings).

    Args:
        scene: the capture (and its ground truth when synthetic).
        policy: ``"expert"`` or ``"noop"``.
        config: the run config.
        graph: an already parsed graph of this capture (skips step 1, e.g. to run two policies on one parse).
        out_dir: where to write the graph files and ``scene.glb`` (None: nothing is written).
    """
    if policy not in POLICIES:
        raise CaptureError(f"--policy: expected one of {list(POLICIES)}, got {policy!r}")
    if policy == "expert" and scene.truth is None:
        raise CaptureError(f"--policy expert needs ground truth; {scene.capture.name} is a real capture (use noop)")
    times = {}
    t0 = time.perf_counter()
    if graph is None:
        graph = parse_capture(scene.capture, make_detector(scene, config), replace(config.parse, up=scene.up))
    times["parse_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jobs = build_tasks(scene, graph, config)
    times["generate_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    objects, placed = [], []
    for k, (node, asset, task, j) in enumerate(jobs):
        res = run_episode(task, policy, config, seed=config.seed + k)
        placed.append(PlacedAsset(node.node_id, node.cue, asset, res.final))
        objects.append({"node_id": node.node_id, "cue": node.cue, "views": len(node.views),
                        "true_object": None if j is None else scene.truth.names[j], "turns": res.turns,
                        "reward": res.reward, "valid": res.valid,
                        "iou_initial": res.initial_metrics["iou_3d"] if j is not None else None,
                        "iou_final": res.final_metrics["iou_3d"] if j is not None else None,
                        "rot_err_initial_deg": res.initial_metrics["rotation_error_deg"] if j is not None else None,
                        "rot_err_final_deg": res.final_metrics["rotation_error_deg"] if j is not None else None})
    times["place_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    supports = [PlacedAsset(n.node_id, n.cue, unit_box(), n.box) for n in graph.nodes if n.cue == SUPPORT_CUE]
    everything = placed + supports
    if config.compose.snap:
        everything = snap_to_supporters(everything, graph.edges, scene.up)
    if config.compose.separate:
        everything = separate_objects(everything, graph.edges, scene.up)
    placed = everything[: len(placed)]
    kept = everything if config.compose.include_supports else placed
    composed = compose_scene(kept, graph.edges, up=scene.up)
    times["compose_s"] = time.perf_counter() - t0
    record = {"capture": scene.capture.name, "frames": len(scene.capture), "policy": policy,
              "n_nodes": len(graph.nodes), "n_objects": len(placed), "n_supports": len(supports),
              "relations": {r: sum(e.relation == r for e in graph.edges) for r in ("support", "containment", "adjacency")},
              "objects": objects, "times": times}
    if scene.truth is not None:
        t0 = time.perf_counter()
        record["metrics"] = score_scene(scene.truth, object_nodes(graph), placed, config)
        times["score_s"] = time.perf_counter() - t0
    if out_dir is not None:
        d = Path(out_dir) / scene.capture.name
        save_scene_graph(graph, d / "scene_graph")
        write_gltf(composed, d / f"scene_{policy}.glb")
        record["files"] = [str(d / "scene_graph.json"), str(d / f"scene_{policy}.glb")]
    return record


METRIC_KEYS = ("map", "ap25", "ap50", "cd_m2", "fscore", "fscore_fine", "cd_m2_matched", "fscore_matched",
               "fscore_fine_matched", "bbox_iou", "object_cd", "object_fscore")


def summarize(records: list[dict]) -> dict:
    """Mean of every metric over the scored scenes (NaN-aware: a scene without a value is skipped)."""
    scored = [r["metrics"] for r in records if "metrics" in r]
    out = {"scenes": len(scored)}
    for k in METRIC_KEYS:
        vals = [s[k] for s in scored if s.get(k) is not None and np.isfinite(s[k])]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def _table(records: list[dict]) -> str:
    head = "| capture | nodes | objects | " + " | ".join(METRIC_KEYS) + " |\n|---|---|---|" + "---|" * len(METRIC_KEYS)
    rows = []
    for r in records:
        m = r.get("metrics", {})
        rows.append(f"| {r['capture']} | {r['n_nodes']} | {r['n_objects']} | "
                    + " | ".join(f"{m[k]:.4f}" if k in m else "-" for k in METRIC_KEYS) + " |")
    return head + "\n" + "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m upstream.run", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", required=True, help="synthetic | synthetic:I | synthetic:I-J | a 7-Scenes folder")
    ap.add_argument("--policy", required=True, choices=POLICIES)
    ap.add_argument("--config", default=None, help="YAML RunConfig (configs/upstream/*.yaml); default: built-in")
    ap.add_argument("--out", default=None, help="write graphs, scenes and results.json here")
    args = ap.parse_args(argv)
    try:
        return _run(args)
    except GizmoError as e:  # a config, capture or task the user can fix: one line, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    config = load_run_config(args.config)
    records = []
    for scene in load_scenes(args.capture, config):
        records.append(run_scene(scene, args.policy, config, out_dir=None if args.out is None else Path(args.out)))
        r = records[-1]
        print(f"{r['capture']}: {r['n_nodes']} nodes ({r['n_objects']} objects), "
              + ", ".join(f"{k} {v:.1f}s" for k, v in r["times"].items()), flush=True)
    print(_table(records))
    summary = summarize(records)
    if summary["scenes"]:
        print("mean over scenes: " + ", ".join(f"{k} {summary[k]:.4f}" for k in METRIC_KEYS))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps({"config": to_dict(config), "capture": args.capture,
                                                      "policy": args.policy, "scenes": records, "summary": summary},
                                                     indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
