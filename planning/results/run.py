"""The orchestration of ``imagine reproduce``: inference, the inpainting scores, the lambda
search, the planning study, the aggregates, the figures and the Markdown section.

Output folder (``--out``)::

    settings.json                   the settings of the last run
    results.json                    every number of the report (format imagine-reproduce/1)
    reproduction.md                 the report section (the same text goes into --docs)
    img/reproduction_fig4.png       the method's Figure 4 (inputs, inpainted, GT; 3 scenes)
    img/reproduction_fig5.png       the method's Figure 5 (one trial's drives, 3 scenes)
    inpainting_lidar.json           inpainting scores (cached)
    lambda_search.json              the trust cost model search (cached)
    lambda_scenes/XX_NNNNNN.json    one training scene of that search (cached)
    scenes/lidar/XX_NNNNNN.json     one scene's trials and per-trial records (cached)
    cache/inpaint/VERSION/KIND/XX/NNNNNN.npz    the network's output per frame (cached)
    stereo_pairs/XX/NNNNNN.npz      stereo BEV pairs (--sk-root; cached)
    inpainting_stereo.json, scenes/stereo/...   the same for the stereo input

Every cached file records a key of the settings it depends on and is recomputed when the key
differs, so a rerun with the same settings skips finished work and a changed setting redoes
exactly what it touches.

The test set is one or more held-out sequences (``test_sequences``, default 10: with several,
held-out worlds); the scenes are shared out between them (``scenes.select_per_sequence``) and
the bootstrap intervals run over the scenes of all of them together. The trust cost model is
chosen on ``lambda_sequences`` (default 00-09), which must not overlap the test sequences.

Scenes (planning and lambda search) are the shards of ``perception.parallel``: serial,
``jobs`` processes or Ray tasks (``ray``), one scene each; a shard writes its scene's file
(so on a Ray cluster ``out`` must be on a file system every node sees) and a finished scene
is read back instead of run. Each scene is deterministic by itself (its trials are seeded by
its sequence and frame), so the results do not depend on the backend or the number of
workers.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from perception.atomic import atomic_save_npz, atomic_write_json, atomic_write_text
from perception.inpainting.data import load_pair
from perception.inpainting.evaluate import default_fills, evaluate_pairs
from perception.inpainting.infer import DEFAULT_WEIGHTS, Inpainter
from perception.parallel import Backend, Shard, backend_for, run_shards, session
from planning.belief import CostKind, TrustConfig
from planning.evaluate import summarize
from planning.grid import UnknownPolicy, downsample_occupied, obstacle_grid
from planning.probabilistic import DEFAULT_LAMBDAS, choose_lambda
from planning.results import report
from planning.results.scenes import (
    BUCKETS,
    Frame,
    assign_buckets,
    load_frames,
    select_per_sequence,
    select_scenes,
    showcase,
)
from planning.results.stats import Targets, aggregate, check_targets, combine_modes
from planning.results.stereo import StereoSource, build_stereo_pairs, stereo_unavailable
from planning.results.study import (
    BASELINE,
    COLUMNS,
    GT,
    OURS,
    LambdaJob,
    SceneJob,
    build_maps,
    records_to_results,
    run_lambda_scene,
    run_scene,
    scene_seed,
    trust_label,
)
from planning.simulate import SimConfig

__all__ = ["ReproConfig", "reproduce", "TEST_SEQUENCE", "TRAIN_SEQUENCES", "FORMAT"]

FORMAT = "imagine-reproduce/1"
TEST_SEQUENCE = "10"
TRAIN_SEQUENCES: tuple[str, ...] = tuple(f"{i:02d}" for i in range(10))
MODES = ("fixed", "random")


@dataclass(frozen=True)
class ReproConfig:
    """Settings of one ``reproduce`` run (distances in planning cells)."""

    data: Path
    out: Path
    test_sequences: tuple[str, ...] = (TEST_SEQUENCE,)  # held-out sequences (worlds)
    lambda_sequences: tuple[str, ...] = TRAIN_SEQUENCES  # where the trust cost model is chosen
    weights: Path = DEFAULT_WEIGHTS
    docs: Path | None = None  # Markdown file whose "## Reproduction" section is replaced
    sk_root: Path | None = None  # SemanticKITTI root, for the stereo study
    jobs: int | None = 1  # workers (None: 1, or with ``ray`` every core / the whole cluster)
    ray: str | None = None  # perception.parallel: None (no Ray), "local" or a cluster address
    seed: int = 0
    scenes: int = 30
    trials: int = 50
    train_scenes: int = 10
    train_trials: int = 20
    lambdas: tuple[float, ...] = DEFAULT_LAMBDAS
    lam: float | None = None  # fixed lambda: no search
    cost_kinds: tuple[str, ...] = ("linear",)  # trust cost forms searched (planning.belief)
    lethal_p: float | None = None  # imagined cells this likely are lethal too (None: never)
    plan_factor: int = 1  # planning grid = map grid pooled by this (1: 0.2 m, 2: 0.4 m)
    # What the robot drives over: "voxel" = the voxel ground truth accumulated over the
    # sequence, unknown = free (the method's protocol: SemanticKITTI's voxel BEV was its
    # truth); "world" = the complete world truth (target_world, falling back to the voxel
    # target where a pair has none), which also holds every obstacle outside the scan's
    # hull, where no fill can help.
    planning_truth: str = "voxel"
    sim: SimConfig = field(default_factory=SimConfig)
    sigma: float = 10.0  # fixed start: Gaussian std around the sensor cell, planning cells
    eval_pairs: int = 0  # test pairs scored for inpainting (0: all)
    boot: int = 2000  # bootstrap resamples
    stereo: bool = True
    stereo_labels: str = "segmenter"  # "segmenter" or "oracle" (the semantic_2 ground truth)
    stereo_geometry: str = "auto"  # ground model decides obstacles: auto (segmenter labels)/on/off
    stereo_confidence: str = "strict"  # reliable-pixel rule of the stereo BEVs: strict (the service's), on, off
    stereo_mask: str = "view"  # cells a stereo BEV imagines: the camera's view (the service's) or hull
    trials_on: str = "all"  # trial cells: free on every column's map (the method's) or "shared"
    seg_weights: Path | None = None  # None: weights/segmenter.pt
    quick: bool = False
    progress: bool = True
    command: str = ""

    def __post_init__(self) -> None:
        for name in ("jobs", "scenes", "trials", "train_scenes", "train_trials", "plan_factor",
                     "boot"):
            if getattr(self, name) is None and name == "jobs":
                continue
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("test_sequences", "lambda_sequences"):
            seqs = getattr(self, name)
            if not seqs or any(not (len(q) == 2 and q.isdigit()) for q in seqs):
                raise ValueError(f"{name} must be two-digit sequence names, got {seqs!r}")
        shared = sorted(set(self.test_sequences) & set(self.lambda_sequences))
        if shared:
            raise ValueError(
                f"--test-sequences and --lambda-sequences share {', '.join(shared)}: the "
                "lambda search must not see the test worlds")
        if self.eval_pairs < 0:
            raise ValueError(f"eval_pairs must be >= 0, got {self.eval_pairs}")
        if not self.lambdas and self.lam is None:
            raise ValueError("give at least one lambda to search, or a fixed lambda")
        if not self.cost_kinds:
            raise ValueError("give at least one cost kind (linear, logodds)")
        for t in self.candidates():  # validates
            TrustConfig(t.lam, t.kind, self.lethal_p)
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma}")
        if self.planning_truth not in ("world", "voxel"):
            raise ValueError(
                f"planning truth must be 'world' or 'voxel', got {self.planning_truth!r}")
        if self.stereo_geometry not in ("auto", "on", "off"):
            raise ValueError(f"stereo geometry must be auto, on or off, got "
                             f"{self.stereo_geometry!r}")
        if self.trials_on not in ("all", "shared"):
            raise ValueError(f"trials must be drawn on 'all' or 'shared' cells, got "
                             f"{self.trials_on!r}")
        if self.stereo_confidence not in ("on", "off", "strict"):
            raise ValueError(f"stereo confidence must be on, off or strict, got "
                             f"{self.stereo_confidence!r}")
        if self.stereo_mask not in ("view", "hull"):
            raise ValueError(f"stereo mask must be view or hull, got {self.stereo_mask!r}")
        if self.stereo_labels not in ("segmenter", "oracle"):
            raise ValueError(
                f"stereo labels must be 'segmenter' or 'oracle', got {self.stereo_labels!r}")

    def backend(self) -> Backend:
        """Where the scenes run (``perception.parallel.backend_for(jobs, ray)``)."""
        return backend_for(self.jobs, self.ray)

    def candidates(self) -> tuple[TrustConfig, ...]:
        """The trust cost models searched on training scenes (or the one fixed by ``lam``)."""
        lams = (self.lam,) if self.lam is not None else self.lambdas
        return tuple(TrustConfig(float(lam), CostKind(k), self.lethal_p)
                     for k in self.cost_kinds for lam in lams)

    def trust_of(self, label: str) -> TrustConfig:
        """A search label (``linear:8``) -> its TrustConfig."""
        kind, _, lam = label.partition(":")
        return TrustConfig(float(lam), CostKind(kind), self.lethal_p)

    @classmethod
    def quick_defaults(cls) -> dict[str, Any]:
        """The reduced study of ``--quick`` (options given explicitly still win)."""
        return {"scenes": 3, "trials": 5, "train_scenes": 2, "train_trials": 3,
                "eval_pairs": 8, "boot": 500, "stereo": False}


def _key(obj: Any) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha1()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None


class InpaintCache:
    """The network's output per frame, kept on disk under ``root/VERSION/KIND/XX/NNNNNN.npz``
    with a digest of the input it was computed from (a changed pair is recomputed)."""

    def __init__(self, inpainter: Inpainter, root: Path) -> None:
        self.inpainter = inpainter
        self.root = Path(root) / inpainter.version
        self.computed = 0
        self.seconds = 0.0

    def get(
        self, kind: str, frame: Frame, classes: np.ndarray, mask: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """-> (completed classes (H, W) uint8, obstacle probability (H, W) float32, seconds
        the network took on this frame when it was computed)."""
        path = self.root / kind / frame.sequence / f"{frame.frame}.npz"
        digest = _digest(classes, mask)
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    if str(z["digest"]) == digest:
                        return z["classes"], z["obstacle_prob"], float(z["seconds"])
            except (KeyError, ValueError, OSError):
                pass  # unreadable or stale: recompute below
        t0 = time.perf_counter()
        res = self.inpainter(classes, mask)
        dt = time.perf_counter() - t0
        self.seconds += dt
        self.computed += 1
        atomic_save_npz(path, classes=res.classes, obstacle_prob=res.obstacle_prob,
                        digest=np.array(digest), seconds=np.array(dt))
        return res.classes, res.obstacle_prob, dt


def _scene_shard(
    job: SceneJob, dest: str, header: dict, progress: Callable[[int], None]
) -> dict:
    """One planning scene as a shard: simulate it, write ``dest`` (header + records)."""
    full = {**header, **run_scene(job)}
    atomic_write_json(Path(dest), full)
    progress(1)
    return full


def _lambda_shard(
    job: LambdaJob, dest: str, key: str, progress: Callable[[int], None]
) -> dict:
    """One training scene of the lambda search as a shard: its scores, written to ``dest``."""
    result = run_lambda_scene(job)
    atomic_write_json(Path(dest), {"key": key, "scene": job.key, "result": result})
    progress(1)
    return result


def _run_scenes(
    shards: Sequence[Shard], backend: Backend, desc: str, progress: bool
) -> list[dict]:
    """Run scene shards on ``backend`` under one tqdm bar -> their results in order."""
    with tqdm(total=len(shards), desc=desc, unit="scene", disable=not progress) as bar:
        return run_shards(shards, backend, progress=bar.update)


def _evenly(files: list[Path], n: int) -> list[Path]:
    if n <= 0 or n >= len(files):
        return files
    idx = np.unique(np.round(np.linspace(0, len(files) - 1, n)).astype(int))
    return [files[i] for i in idx]


def _has_world(path: Path) -> bool:
    with np.load(path, allow_pickle=False) as z:
        return "target_world" in z.files


class _Lookup:
    """A fill that returns precomputed network outputs, found by the digest of its input."""

    def __init__(self, table: dict[str, np.ndarray]) -> None:
        self.table = table

    def __call__(self, classes: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return self.table[_digest(np.asarray(classes, np.uint8), np.asarray(mask, bool))]


def _inpainting_scores(
    cfg: ReproConfig, frames: list[Frame], cache: InpaintCache, kind: str
) -> dict:
    """evaluate_pairs for ours and the simple fills, on the voxel target (the method's) and on
    the world truth when every pair has one. Cached in OUT/inpainting_KIND.json."""
    files = _evenly(sorted(f.path for f in frames), cfg.eval_pairs)
    by_path = {f.path: f for f in frames}
    key = _key({"v": 1, "weights": cache.inpainter.version, "files": [str(p) for p in files],
                "digests": [_digest(*load_pair(p, "voxel")[:2]) for p in files]})
    path = cfg.out / f"inpainting_{kind}.json"
    old = _read_json(path)
    if old and old.get("key") == key:
        return old["scores"]
    table: dict[str, np.ndarray] = {}
    seconds = []
    for p in tqdm(files, desc=f"inpaint {kind}", unit="pair", disable=not cfg.progress):
        inp, mask, _ = load_pair(p, "voxel")
        done, _, dt = cache.get(kind, by_path[p], inp, mask)
        table[_digest(inp, mask)] = done
        seconds.append(dt)
    fills = default_fills(_Lookup(table))
    scores: dict[str, Any] = {}
    targets: list[Literal["voxel", "world"]] = ["voxel"]
    if all(_has_world(p) for p in files):
        targets.append("world")
    for target in targets:
        scores[target], _ = evaluate_pairs(files, fills, target, examples=0, progress=False)
        # The fill only looked its answer up: report the network's own time per pair.
        scores[target]["methods"]["ours"]["ms_per_pair"] = round(1000 * float(np.mean(seconds)), 2)
    atomic_write_json(path, {"key": key, "scores": scores})
    return scores


def _plan_gt(path: Path, truth: str = "world") -> tuple[np.ndarray, str]:
    """The truth the robot drives over: with ``truth="world"`` target_world when present, else
    (and with ``truth="voxel"``) the voxel target."""
    src = "target_world" if truth == "world" and _has_world(path) else "target"
    return load_pair(path, "world" if src == "target_world" else "voxel")[2], src


def _lambda_search(
    cfg: ReproConfig, train: list[Frame], cache: InpaintCache, backend: Backend
) -> dict:
    """Choose the trust cost model (kind and lambda) on training scenes (cached in
    OUT/lambda_search.json)."""
    cands = cfg.candidates()
    if len(cands) == 1:
        source = "given (--lambda)" if cfg.lam is not None else "the only candidate"
        return {"chosen": trust_label(cands[0]), "source": source, "means": {}, "scenes": []}
    chosen = select_scenes(train, cfg.train_scenes)
    if not chosen:
        raise ValueError(
            f"{cfg.data}: no training pairs (sequences "
            f"{report.format_sequences(cfg.lambda_sequences)}) to choose lambda on; "
            "pass --lambda to fix it"
        )
    key = _key({"v": 2, "weights": cache.inpainter.version, "cands": [trust_label(t) for t in
                cands], "lethal_p": cfg.lethal_p, "truth": cfg.planning_truth,
                "factor": cfg.plan_factor, "sim": asdict(cfg.sim),
                "trials": cfg.train_trials, "seed": cfg.seed, "sigma": cfg.sigma,
                "scenes": [f.key for f in chosen]})
    path = cfg.out / "lambda_search.json"
    old = _read_json(path)
    if old and old.get("key") == key:
        return old["result"]

    def job(f: Frame) -> LambdaJob:
        inp, mask, _ = load_pair(f.path, "voxel")
        gt_classes, _ = _plan_gt(f.path, cfg.planning_truth)
        done, prob, _ = cache.get("lidar", f, inp, mask)
        gt = downsample_occupied(obstacle_grid(gt_classes, UnknownPolicy.FREE), cfg.plan_factor)
        return LambdaJob(f.key, inp, done, prob, gt, cands, cfg.plan_factor, cfg.train_trials,
                         scene_seed(cfg.seed, f.sequence, f.frame), cfg.sigma, cfg.sim)

    folder = cfg.out / "lambda_scenes"
    per_scene: dict[str, dict] = {}
    todo: list[Frame] = []
    for f in chosen:  # a scene finished by an interrupted search is read back
        done_doc = _read_json(folder / f"{f.key}.json")
        if done_doc and done_doc.get("key") == key and "result" in done_doc:
            per_scene[f.key] = done_doc["result"]
        else:
            todo.append(f)
    shards = [Shard(_lambda_shard, (job(f), str(folder / f"{f.key}.json"), key)) for f in todo]
    results = _run_scenes(shards, backend, "lambda search", cfg.progress)
    per_scene.update({f.key: r for f, r in zip(todo, results, strict=True)})
    scores = [dict(per_scene[f.key]["scores"].items()) for f in chosen]
    best, means = choose_lambda(scores)
    result = {
        "chosen": best,
        "source": "search on training scenes",
        "means": {str(k): v for k, v in means.items()},
        "scenes": [{**f.to_dict(), **per_scene[f.key]} for f in chosen],
    }
    atomic_write_json(path, {"key": key, "result": result})
    return result


def _planning(
    cfg: ReproConfig, kind: str, selected: list[Frame], cache: InpaintCache, lam: str,
    backend: Backend,
) -> tuple[dict[str, dict], int]:
    """Run (or load) every selected scene's study -> ({frame key: scene document}, number of
    scenes computed in this run). ``lam``: the chosen trust cost model's label."""
    prob = cfg.trust_of(lam)
    key = _key({"v": 2, "weights": cache.inpainter.version, "kind": kind, "lam": lam,
                "truth": cfg.planning_truth,
                "lethal_p": cfg.lethal_p, "factor": cfg.plan_factor, "sim": asdict(cfg.sim),
                "trials": cfg.trials, "seed": cfg.seed, "sigma": cfg.sigma,
                **({"trials_on": cfg.trials_on} if cfg.trials_on != "all" else {})})
    folder = cfg.out / "scenes" / kind
    docs: dict[str, dict] = {}
    todo: list[Frame] = []
    for f in selected:
        old = _read_json(folder / f"{f.key}.json")
        if old and old.get("key") == key and old.get("digest") == _digest(
            *load_pair(f.path, "voxel")[:2]
        ):
            docs[f.key] = old
        else:
            todo.append(f)

    def shard(f: Frame) -> Shard:
        inp, mask, _ = load_pair(f.path, "voxel")
        gt_classes, src = _plan_gt(f.path, cfg.planning_truth)
        done, p, _ = cache.get(kind, f, inp, mask)
        maps = build_maps(inp, mask, done, p, gt_classes, prob, cfg.plan_factor)
        header = {"key": key, "gt_source": src, "digest": _digest(inp, mask),
                  "frame": f.to_dict()}
        job = SceneJob(f.key, maps, cfg.trials, scene_seed(cfg.seed, f.sequence, f.frame),
                       cfg.sigma, cfg.sim, cfg.trials_on)
        return Shard(_scene_shard, (job, str(folder / f"{f.key}.json"), header))

    shards = [shard(f) for f in todo]
    for f, full in zip(todo, _run_scenes(shards, backend, f"planning ({kind})", cfg.progress),
                       strict=True):
        docs[f.key] = full
    return {f.key: docs[f.key] for f in selected}, len(todo)


def _summaries(doc: dict) -> dict[str, dict]:
    """mode -> column -> the method's MapSummary of one scene."""
    return {
        mode: {c: summarize(records_to_results(doc["records"][mode][c])) for c in COLUMNS}
        for mode in MODES
    }


def _aggregates(cfg: ReproConfig, docs: dict[str, dict], buckets: dict[str, str]) -> dict:
    def agg(keys: list[str]) -> dict:
        out = {}
        for mode in (*MODES, "both"):
            recs = [
                combine_modes([docs[k]["records"][m] for m in MODES]) if mode == "both"
                else docs[k]["records"][mode]
                for k in keys
            ]
            out[mode] = aggregate(recs, COLUMNS, BASELINE, GT, boot=cfg.boot, seed=cfg.seed,
                                  ours=OURS)
        return out

    keys = list(docs)
    overall = agg(keys)
    per_bucket = {b: agg([k for k in keys if buckets[k] == b]) for b in BUCKETS
                  if any(buckets[k] == b for k in keys)}
    targets = check_targets({m: overall[m] for m in MODES},
                            {b: {m: a[m] for m in MODES} for b, a in per_bucket.items()},
                            OURS, BASELINE, Targets.for_truth(cfg.planning_truth))
    out = {"overall": overall, "buckets": per_bucket, "targets": targets}
    # The paired means above keep only trials that every column reached. The argmax and nearest
    # columns wall off goals that they fill with obstacles, and they do so more often the more
    # is imagined, which shifts the common trials to short ones. Paired on the baseline, ours and
    # GT alone, the trials depend only on the columns the trust-aware claim is about.
    out["ours_only"] = {
        mode: aggregate(
            [combine_modes([docs[k]["records"][m] for m in MODES]) if mode == "both"
             else docs[k]["records"][mode] for k in keys],
            (BASELINE, OURS, GT), BASELINE, GT, boot=cfg.boot, seed=cfg.seed)
        for mode in (*MODES, "both")
    }
    seqs = sorted({_sequence_of(k) for k in keys})
    if len(seqs) > 1:  # one block per test world (the overall intervals pool them all)
        out["sequences"] = {q: agg([k for k in keys if _sequence_of(k) == q]) for q in seqs}
    return out


def _sequence_of(key: str) -> str:
    """The sequence of a scene key ``XX_NNNNNN``."""
    return key.partition("_")[0]


def _planning_doc(
    selected: list[Frame], buckets: dict[str, str], docs: dict[str, dict], computed: int,
    aggregates: dict,
) -> dict:
    return {
        "scenes": [{**f.to_dict(), "bucket": buckets[f.key],
                    "gt_source": docs[f.key]["gt_source"]} for f in selected],
        "scenes_computed": computed,
        "showcase": {b: f.key for b, f in showcase(selected).items()},
        "per_scene": {k: {m: {c: s.to_dict() for c, s in per.items()}
                          for m, per in _summaries(d).items()}
                      for k, d in docs.items()},
        **aggregates,
    }


def _stereo_study(
    cfg: ReproConfig, test: list[Frame], selected: list[Frame], buckets: dict[str, str],
    cache: InpaintCache, lam: str, backend: Backend,
) -> tuple[dict, dict | None, dict | None, dict[str, Frame]]:
    """-> (stereo status, inpainting scores, planning document, stereo frames by key); the
    last three empty when stereo does not run. Planning uses the frames the lidar study chose
    (same scenes, same buckets), as far as they have a stereo pair."""
    if not cfg.stereo:
        return {"available": False, "reason": "skipped (--quick or --no-stereo)"}, None, None, {}
    geometry = cfg.stereo_geometry == "on" or (
        cfg.stereo_geometry == "auto" and cfg.stereo_labels == "segmenter")
    src = None if cfg.sk_root is None else StereoSource(
        Path(cfg.sk_root), cfg.stereo_labels,  # type: ignore[arg-type]
        None if cfg.seg_weights is None else Path(cfg.seg_weights), geometry,
        cfg.stereo_confidence, cfg.stereo_mask)  # type: ignore[arg-type]
    reason = stereo_unavailable(src)
    if reason is not None or src is None:
        return {"available": False, "reason": reason}, None, None, {}
    frames, skipped = build_stereo_pairs(src, test, cfg.out / "stereo_pairs", cfg.progress,
                                         backend=backend)
    if not frames:
        first = skipped[0] if skipped else "none"
        return ({"available": False, "reason": f"not available: no test frame has a stereo "
                 f"pair (first: {first})"}, None, None, {})
    scores = _inpainting_scores(cfg, frames, cache, "stereo")
    by_key = {f.key: f for f in frames}
    chosen = [by_key[f.key] for f in selected if f.key in by_key]
    docs, computed = _planning(cfg, "stereo", chosen, cache, lam, backend)
    plan = _planning_doc(chosen, buckets, docs, computed, _aggregates(cfg, docs, buckets))
    plan["showcase"] = {b: f.key for b, f in showcase(selected).items() if f.key in by_key}
    from perception.stereo.confidence import STRICT_LABEL_PROB

    status = {
        "available": True,
        "reason": "SGBM disparity, labels from the "
        + ("default segmenter" if cfg.stereo_labels == "segmenter"
           else "ground-truth semantic_2 images (oracle)")
        + (", obstacles decided by the ground model where they disagree (geometry)"
           if geometry else "")
        + {"on": ", unreliable disparities dropped (stereo confidence)",
           "strict": ", unreliable disparities and segmenter probabilities below "
           f"{STRICT_LABEL_PROB} dropped (strict stereo confidence, the service's default)",
           "off": ", every disparity kept (no stereo confidence)"}[cfg.stereo_confidence]
        + {"view": "; every unobserved cell of the camera's view imagined (the service's "
                   "default)",
           "hull": "; the cells inside the observed cells' hull imagined (the method's "
                   "mask)"}[cfg.stereo_mask],
        "confidence": cfg.stereo_confidence,
        "mask": cfg.stereo_mask,
        "labels": cfg.stereo_labels,
        "pairs": len(frames),
        "skipped": skipped,
    }
    return status, scores, plan, by_key


def _figures(
    cfg: ReproConfig, selected: list[Frame], docs: dict[str, dict], cache: InpaintCache,
    lam: str, img_dir: Path, stereo: dict[str, Frame],
) -> dict[str, str | bool]:
    """Figure 4 and Figure 5 for the showcase scenes -> {figure: file name}. Figure 4 gets the
    stereo columns when every showcase scene has a stereo pair (``fig4_stereo``: whether)."""
    shows = showcase(selected)
    with_stereo = bool(stereo) and all(f.key in stereo for f in shows.values())
    prob = cfg.trust_of(lam)
    fig4_rows: list[list[np.ndarray]] = []
    fig5_rows: list[list[np.ndarray]] = []
    for f in shows.values():
        inp, mask, _ = load_pair(f.path, "voxel")
        gt_classes, _ = _plan_gt(f.path, cfg.planning_truth)
        done, p, _ = cache.get("lidar", f, inp, mask)
        extra = None
        if with_stereo:
            sf = stereo[f.key]
            s_inp, s_mask, _ = load_pair(sf.path, "voxel")
            extra = (s_inp, s_mask, cache.get("stereo", sf, s_inp, s_mask)[0])
        fig4_rows += report.figure4_rows(inp, mask, done, gt_classes, extra)
        maps = build_maps(inp, mask, done, p, gt_classes, prob, cfg.plan_factor)
        fig5_rows.append(report.figure5_row(maps.beliefs, docs[f.key]["figure"]))
    out: dict[str, str | bool] = {}
    if fig4_rows:
        cols = report.FIG4_COLUMNS_STEREO if with_stereo else report.FIG4_COLUMNS
        report.write_figure(img_dir / report.FIG4, fig4_rows, cols)
        out["fig4"] = report.FIG4
        out["fig4_stereo"] = with_stereo
    if fig5_rows:
        report.write_figure(img_dir / report.FIG5, fig5_rows, report.FIG5_COLUMNS)
        out["fig5"] = report.FIG5
    return out


def reproduce(cfg: ReproConfig) -> dict:
    """Run the whole study (see the module docstring) -> the results document."""
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    out = cfg.out
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder")
    if not Path(cfg.data).is_dir():
        raise FileNotFoundError(f"--data {cfg.data}: pair folder not found")
    weights = Path(cfg.weights)
    if not weights.is_file():
        raise FileNotFoundError(
            f"--weights {weights}: inpainting weights not found (train with 'imagine train' "
            "and pass RUN_DIR/inpaint.pt)"
        )
    test = load_frames(cfg.data, list(cfg.test_sequences))
    have = {f.sequence for f in test}
    for q in cfg.test_sequences:
        if q not in have:
            raise ValueError(f"--data {cfg.data}: no pairs of the test sequence {q} "
                             f"({cfg.data}/{q}/*.npz)")
    train = load_frames(cfg.data, list(cfg.lambda_sequences))
    backend = cfg.backend()
    out.mkdir(parents=True, exist_ok=True)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
    atomic_write_json(out / "settings.json", settings)

    with session(backend):  # one Ray (when --ray) for every stage
        doc = _study(cfg, test, train, backend, settings, timing)
    doc["timing_s"]["total"] = round(time.perf_counter() - t_start, 2)
    atomic_write_json(out / "results.json", doc)
    text = report.section_markdown(doc, "img")
    atomic_write_text(out / "reproduction.md", text)
    if cfg.docs is not None:
        docs_img = Path(cfg.docs).parent / "img"
        for name in (report.FIG4, report.FIG5):
            if name not in doc["figures"].values():
                continue
            docs_img.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(out / "img" / name, docs_img / f".{name}.tmp")
            os.replace(docs_img / f".{name}.tmp", docs_img / name)
        report.update_section(Path(cfg.docs), report.HEADING, text)
    return doc


def _study(
    cfg: ReproConfig, test: list[Frame], train: list[Frame], backend: Backend, settings: dict,
    timing: dict[str, float],
) -> dict:
    """Every stage of ``reproduce`` after its checks -> the results document (its total time
    filled in by the caller)."""
    t_start = time.perf_counter()
    out = cfg.out
    weights = Path(cfg.weights)
    t0 = time.perf_counter()
    inpainter = Inpainter.load(weights)
    cache = InpaintCache(inpainter, out / "cache" / "inpaint")
    timing["load weights"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    scores = _inpainting_scores(cfg, test, cache, "lidar")
    timing["inpainting scores"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    lam_doc = _lambda_search(cfg, train, cache, backend)
    lam = str(lam_doc["chosen"])
    timing["lambda search"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    selected = select_per_sequence(test, cfg.scenes)
    buckets = assign_buckets(selected)
    docs, computed = _planning(cfg, "lidar", selected, cache, lam, backend)
    timing["planning study"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    aggregates = _aggregates(cfg, docs, buckets)
    timing["aggregates"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    stereo_status, stereo_scores, stereo_plan, stereo_frames = _stereo_study(
        cfg, test, selected, buckets, cache, lam, backend)
    timing["stereo study"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    img_dir = out / "img"
    figures = _figures(cfg, selected, docs, cache, lam, img_dir, stereo_frames)
    timing["figures"] = time.perf_counter() - t0
    timing["network inference (within the stages above)"] = cache.seconds
    timing["total"] = time.perf_counter() - t_start
    per_seq = {q: sum(f.sequence == q for f in test) for q in cfg.test_sequences}

    gt_sources = sorted({d["gt_source"] for d in docs.values()})
    doc: dict[str, Any] = {
        "format": FORMAT,
        "command": cfg.command,
        "quick": cfg.quick,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}",
        "settings": settings,
        "weights": {"path": str(weights), "version": inpainter.version,
                    "pool_factor": inpainter.pool_factor},
        "backend": backend.describe(),
        "test": {
            # "sequence": the one string older readers of results.json know
            "sequence": ",".join(cfg.test_sequences),
            "sequences": list(cfg.test_sequences),
            "pairs": len(test),
            "pairs_per_sequence": per_seq,
            "scenes_per_sequence": {q: sum(f.sequence == q for f in selected)
                                    for q in cfg.test_sequences},
            "train_pairs": len(train),
            "lambda_sequences": list(cfg.lambda_sequences),
            "planning_gt": gt_sources,
        },
        "planning_grid": {"shape": next(iter(docs.values()))["shape"],
                          "cell_m": _cell_m(test[0].path) * cfg.plan_factor,
                          "factor": cfg.plan_factor},
        "inpainting": {"lidar": scores},
        "stereo": stereo_status,
        "lambda": lam_doc,
        "planning": {"lidar": _planning_doc(selected, buckets, docs, computed, aggregates)},
        "figures": figures,
        "inference_computed": cache.computed,
        "timing_s": {k: round(v, 2) for k, v in timing.items()},
    }
    if stereo_scores is not None and stereo_plan is not None:
        doc["inpainting"]["stereo"] = stereo_scores
        doc["planning"]["stereo"] = stereo_plan
    return doc


def _cell_m(path: Path) -> float:
    """The pair's cell size in metres (from its meta; 0.2 when absent)."""
    from perception.inpainting.data import pair_meta

    return float(pair_meta(path).get("grid", {}).get("resolution", 0.2))


def with_quick(cfg: ReproConfig, explicit: set[str]) -> ReproConfig:
    """``cfg`` with the quick defaults for every field not in ``explicit``."""
    return replace(cfg, quick=True,
                   **{k: v for k, v in ReproConfig.quick_defaults().items() if k not in explicit})
