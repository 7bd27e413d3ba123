"""The report of ``imagine reproduce``: its Markdown section, its figures, and the in-place
update of that section in a shared results file."""

from __future__ import annotations

import fcntl
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from perception.atomic import atomic_write_text
from perception.inpainting.evaluate import example_grid, results_markdown
from perception.render import obstacle_rgb, render_bev, write_png
from planning.evaluate import MapSummary, Stat, draw_paths, markdown_table
from planning.results.stats import fmt_ci
from planning.results.study import ARGMAX, BASELINE, COLUMNS, GT, OURS
from planning.simulate import Outcome, TrialResult
from planning.trials import StartMode, Trial, TrialSet

__all__ = [
    "HEADING",
    "FIG4",
    "FIG5",
    "FIG4_COLUMNS",
    "FIG4_COLUMNS_STEREO",
    "FIG5_COLUMNS",
    "obstacle_rgb",
    "figure4_rows",
    "figure5_row",
    "write_figure",
    "format_sequences",
    "section_markdown",
    "replace_section",
    "update_section",
]

HEADING = "## Reproduction"
FIG4 = "reproduction_fig4.png"
FIG5 = "reproduction_fig5.png"
FIG4_COLUMNS = ("lidar input", "inpainted", "ground truth")
FIG4_COLUMNS_STEREO = ("lidar input", "inpainted", "stereo input", "inpainted", "ground truth")
FIG5_COLUMNS = (BASELINE, OURS, ARGMAX, GT)
_MODE_TITLE = {"fixed": "fixed start", "random": "random start", "both": "both start modes"}


def figure4_rows(
    classes: np.ndarray,
    mask: np.ndarray,
    inpainted: np.ndarray,
    gt: np.ndarray,
    stereo: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> list[list[np.ndarray]]:
    """One scene of Figure 4: a semantic row (lidar input with its mask white, inpainted,
    [stereo input, inpainted,] GT) and an obstacle row of the same maps. ``stereo``: the
    stereo input's (classes, mask, inpainted)."""
    sem = [render_bev(classes, mask), render_bev(inpainted)]
    maps = [classes, inpainted]
    if stereo is not None:
        s_cls, s_mask, s_done = stereo
        sem += [render_bev(s_cls, s_mask), render_bev(s_done)]
        maps += [s_cls, s_done]
    sem.append(render_bev(gt))
    maps.append(gt)
    return [sem, [obstacle_rgb(m) for m in maps]]


def _result(drive: Mapping) -> TrialResult:
    path = tuple((r, c) for r, c in np.asarray(drive["path"], np.int64).reshape(-1, 2).tolist())
    disc = tuple(
        (r, c) for r, c in np.asarray(drive["discovered"], np.int64).reshape(-1, 2).tolist()
    )
    return TrialResult(Outcome(drive["outcome"]), int(drive["moves"]), int(drive["replans"]),
                       path, discovered=disc)


def figure5_row(beliefs: Mapping[str, np.ndarray], figure: Mapping) -> list[np.ndarray]:
    """One scene of Figure 5: the stored drive of its figure trial over each column's belief
    (``planning.evaluate.draw_paths``), labelled with its moves and replans."""
    shape = next(iter(beliefs.values())).shape
    trial = TrialSet(StartMode.FIXED, 0, shape,
                     (Trial(tuple(figure["start"]), tuple(figure["goal"])),))
    row = []
    for name in FIG5_COLUMNS:
        drive = figure["drives"][name]
        img = np.ascontiguousarray(draw_paths(beliefs[name], [_result(drive)], trial,
                                              min_size=300))
        label = f"{drive['moves']} moves, {drive['replans']} replans"
        if drive["outcome"] != "reached":
            label += f" ({drive['outcome']})"
        (w, h), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        y = img.shape[0] - 6
        cv2.rectangle(img, (0, y - h - 4), (w + 8, img.shape[0]), (255, 255, 255), -1)
        cv2.putText(img, label, (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
        row.append(img)
    return row


def write_figure(path: Path, rows: list[list[np.ndarray]], columns: Sequence[str]) -> None:
    """Tile rows of equally sized RGB images under column titles; write the PNG atomically."""
    write_png(path, example_grid(rows, columns))


def format_sequences(seqs: Sequence[str]) -> str:
    """``["00", "01", "02", "05"]`` -> ``"00-02, 05"``: runs of consecutive sequences as
    ranges (the ``--sequences`` syntax)."""
    nums = sorted({int(q) for q in seqs})
    parts: list[str] = []
    i = 0
    while i < len(nums):
        j = i
        while j + 1 < len(nums) and nums[j + 1] == nums[j] + 1:
            j += 1
        parts.append(f"{nums[i]:02d}" if i == j else f"{nums[i]:02d}-{nums[j]:02d}")
        i = j + 1
    return ", ".join(parts)


def _test_sequences(doc: Mapping) -> list[str]:
    """The test sequences of a results document (older ones name a single ``sequence``)."""
    t = doc["test"]
    return list(t.get("sequences") or str(t["sequence"]).split(","))


def _lambda_sequences(doc: Mapping) -> str:
    return format_sequences(doc["test"].get("lambda_sequences") or [f"{i:02d}" for i in range(10)])


def _summary(d: Mapping) -> MapSummary:
    def stat(s: Mapping) -> Stat:
        return Stat(s["mean"], s["std"], int(s["n"]))

    return MapSummary(int(d["trials"]), int(d["reached"]), int(d["no_path"]), int(d["budget"]),
                      stat(d["path_steps_moves"]), stat(d["replans"]), stat(d["replans_no_path"]))


def _candidate_order(item: tuple[str, float]) -> tuple[str, float]:
    """``("linear:16", x)`` -> ("linear", 16.0): kinds together, lambdas ascending."""
    kind, _, lam = item[0].partition(":")
    try:
        return kind, float(lam)
    except ValueError:
        return kind, float("inf")


def _met(flag: bool | None) -> str:
    return "n/a" if flag is None else ("**met**" if flag else "**missed**")


def _value(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{100 * v:.1f}%"
    return str(v)


def _aggregate_table(agg: Mapping, mode: str) -> list[str]:
    cols = list(agg["columns"])
    lines = [
        f"#### {_MODE_TITLE[mode].capitalize()}: {agg['scenes']} scenes, "
        f"{agg['paired_trials']} paired trials ({agg['paired_scenes']} scenes with any)",
        "",
        "| | " + " | ".join(cols) + " |",
        "|---|" + "---:|" * len(cols),
    ]
    rows = (
        ("path steps (moves)", lambda c: fmt_ci(c["steps"])),
        ("replans", lambda c: fmt_ci(c["replans"], 2)),
        ("replans (no path found)", lambda c: fmt_ci(c["replans_no_path"], 2)),
        ("success", lambda c: fmt_ci(c["success"], 1, pct=True)),
    )
    for label, cell in rows:
        lines.append(f"| {label} | " + " | ".join(cell(agg["columns"][c]) for c in cols) + " |")
    return lines + [""]


def _cuts_table(overall: Mapping) -> list[str]:
    lines = [
        "| column | start | path steps cut | replans cut | baseline-to-GT gap closed |",
        "|---|---|---:|---:|---:|",
    ]
    for c in COLUMNS:
        if c in (BASELINE,):
            continue
        for mode in ("fixed", "random", "both"):
            a = overall[mode]
            v = a["vs_baseline"][c]
            gap = fmt_ci(a["gap_closed"][c], 1, pct=True) if c in a["gap_closed"] else "-"
            lines.append(
                f"| {c} | {mode} | {fmt_ci(v['steps_cut'], 1, pct=True)} | "
                f"{fmt_ci(v['replans_cut'], 1, pct=True)} | {gap} |"
            )
    return lines + [""]


def _ours_only_table(ours_only: Mapping | None) -> list[str]:
    """The cuts paired on the baseline, ours and GT alone (studies run before it have none)."""
    if not ours_only:
        return []
    lines = [
        f"Paired on `{BASELINE}`, `{OURS}` and `{GT}` only: the trials these three reached, "
        "whatever the argmax and nearest fills did (they wall off the goals they fill with "
        "obstacles, so the trials every column reached are the shorter ones), [95% CI]:",
        "",
        "| start | paired trials | path steps cut | replans cut | baseline-to-GT gap closed |",
        "|---|---:|---:|---:|---:|",
    ]
    for mode in ("fixed", "random", "both"):
        a = ours_only[mode]
        v = a["vs_baseline"][OURS]
        lines.append(
            f"| {mode} | {a['paired_trials']} | {fmt_ci(v['steps_cut'], 1, pct=True)} | "
            f"{fmt_ci(v['replans_cut'], 1, pct=True)} | "
            f"{fmt_ci(a['gap_closed'][OURS], 1, pct=True)} |"
        )
    return lines + [""]


def _bucket_table(buckets: Mapping, name: str = "bucket") -> list[str]:
    cols = list(COLUMNS)
    lines = [
        f"| {name} | start | scenes | " + " | ".join(cols) + " |",
        "|---|---|---:|" + "---:|" * len(cols),
    ]
    for b, per_mode in buckets.items():
        for mode in ("fixed", "random"):
            a = per_mode[mode]
            cells = []
            for c in cols:
                s, r = a["columns"][c]["steps"]["mean"], a["columns"][c]["replans"]["mean"]
                cells.append("-" if s is None else f"{s:.1f} / {r:.2f}")
            lines.append(f"| {b} | {mode} | {a['scenes']} | " + " | ".join(cells) + " |")
    return lines + [""]


def _planning_md(p: Mapping, title: str, targets_title: str) -> list[str]:
    """Aggregate tables, cuts, buckets and targets of one planning study."""
    lines = [
        title,
        "",
        "mean over scenes of each scene's mean over the trials that reached the goal on every "
        "column (paired), [95% bootstrap CI over scenes]; success and replans (no path found) "
        "pooled over all trials.",
        "",
    ]
    for mode in ("fixed", "random"):
        lines += _aggregate_table(p["overall"][mode], mode)
    lines += ["Relative to the baseline (`input`), paired, [95% CI]:", "",
              *_cuts_table(p["overall"]),
              *_ours_only_table(p.get("ours_only")),
              "By difficulty bucket, path steps / replans (paired means):", "",
              *_bucket_table(p["buckets"])]
    if p.get("sequences"):
        lines += ["By test sequence, path steps / replans (paired means):", "",
                  *_bucket_table(p["sequences"], "sequence")]
    lines += [targets_title, "", "| target (inpainted vs baseline) | fixed start | random start "
              "| |", "|---|---:|---:|---|"]
    for row in p["targets"]:
        v = row["values"]
        lines.append(f"| {row['target']} | {_value(v.get('fixed'))} | {_value(v.get('random'))} "
                     f"| {_met(row['met'])} |")
    return lines + ["", "A target is met when it holds for both start modes.", ""]


def _intro_md(doc: Mapping) -> list[str]:
    """Command, data, protocol and what each column is."""
    s = doc["settings"]
    grid = doc["planning_grid"]
    t = doc["timing_s"]
    lines = [HEADING, ""]
    if doc.get("quick"):
        lines += ["**Quick run (reduced settings): a smoke test of the pipeline, not results.**",
                  ""]
    lines += [
        f"Command: `{doc['command'] or 'imagine reproduce'}` on {doc['machine']}; "
        f"{t['total']:.0f} s in all. Weights `{doc['weights']['path']}` (version "
        f"{doc['weights']['version']}, network at 1/{doc['weights']['pool_factor']} of the map "
        "resolution).",
        "",
        f"{_test_set_md(doc)} "
        f"({doc['test']['train_pairs']} training pairs in {_lambda_sequences(doc)}, where the "
        "trust cost model is chosen). Planning on a "
        f"{grid['shape'][0]}x{grid['shape'][1]} grid of {grid['cell_m']:g} m cells (the map grid"
        + (f" pooled by {grid['factor']}, a coarse cell occupied if any fine cell is"
           if grid["factor"] > 1 else "")
        + "; the method planned on about 0.23 m cells), sensor range "
        f"{s['sim']['sensor_range']:g} cells, full 360-degree sense every "
        f"{s['sim']['sense_every']} moves, {s['trials']} trials per start mode and scene "
        f"(fixed: Gaussian with sigma {s['sigma']:g} cells around the sensor cell; random: "
        f"uniform), seed {s['seed']}"
        + ("; start and goal drawn on cells free on the baseline and the truth, the same for "
           "every network (`--trials-on shared`; a goal inside a walls column's imagined "
           "obstacle is that column's failure)" if s.get("trials_on") == "shared" else "")
        + ". The robot drives over "
        + " / ".join("the complete world-truth BEV (`target_world`)" if g == "target_world"
                     else "the voxel ground truth (`target`)" for g in doc["test"]["planning_gt"])
        + "; unknown ground-truth cells count as free. Path steps are moves (the method counted "
        "visited cells, moves + 1). Columns: `input` = the lidar BEV with unknown = free (the "
        "baseline), `inpainted` = ours, the trust-aware planner on the network's belief (only "
        "observed obstacles are walls; an imagined cell costs more the likelier it is an "
        "obstacle, see *Trust-aware planning* below), `argmax` = the network's argmax map with "
        "imagined obstacles as walls (the method's column), `nearest` = nearest-label fill "
        "(walls), `GT`.",
        "",
    ]
    return lines


def _test_set_md(doc: Mapping) -> str:
    """'Test sequence 10: 96 pairs.' or, with several held-out worlds, their list and pairs
    per sequence."""
    seqs = _test_sequences(doc)
    t = doc["test"]
    if len(seqs) == 1:
        return f"Test sequence {seqs[0]}: {t['pairs']} pairs"
    per = t.get("pairs_per_sequence", {})
    return (f"Test sequences {', '.join(seqs)} ({len(seqs)} held-out worlds): {t['pairs']} pairs"
            + (" (" + ", ".join(f"{q}: {per[q]}" for q in seqs if q in per) + ")" if per else ""))


def _inpainting_md(doc: Mapping) -> list[str]:
    """Inpainting scores inside the mask, lidar and (when run) stereo input."""
    lines = [
        "### Inpainting (lidar input)",
        "",
        "Scores in percent inside the inpaint mask (the method's mIoU) against the voxel target; "
        "`free` is unknown-as-free (road), `majority` the scan's most common class.",
        "",
    ]
    scores = doc["inpainting"]["lidar"]
    lines += [results_markdown(scores["voxel"])]
    if "world" in scores:
        lines += ["Against the complete world truth (`target_world`):", "",
                  results_markdown(scores["world"])]
    else:
        lines += [f"Stereo input: {doc['stereo']['reason']}.", ""]

    stereo_scores = doc["inpainting"].get("stereo")
    if stereo_scores is not None:
        lines += ["### Inpainting (stereo input)", "",
                  f"Stereo input: {doc['stereo']['reason']}; {doc['stereo']['pairs']} test "
                  "pairs (targets as for the lidar input).", "",
                  results_markdown(stereo_scores["voxel"])]
        if "world" in stereo_scores:
            lines += ["Against the complete world truth (`target_world`):", "",
                      results_markdown(stereo_scores["world"])]
    return lines


def _scenes_md(doc: Mapping) -> list[str]:
    """How the planning scenes were chosen, and the aggregate planning tables."""
    lid = doc["planning"]["lidar"]
    sc = lid["scenes"]
    seqs = _test_sequences(doc)
    if len(seqs) == 1:
        rule = (f"Rule: the {doc['test']['pairs']} test frames sorted by difficulty (the share "
                f"of the hull that is unknown), {len(sc)} frames at evenly spaced quantiles")
    else:
        per = {q: sum(x["sequence"] == q for x in sc) for q in seqs}
        rule = (f"Rule: {len(sc)} scenes shared out evenly between the {len(seqs)} test "
                "sequences (" + ", ".join(f"{q}: {n}" for q, n in per.items()) + "); within "
                "each, its frames sorted by difficulty (the share of the hull that is unknown) "
                "and taken at evenly spaced quantiles; the intervals below run over the scenes "
                "of all test sequences together")
    lines = [
        "### Planning: scenes",
        "",
        f"{rule}; easy / medium / hard = terciles of those by difficulty; the showcase scene of "
        f"a bucket is its middle frame. {lid['scenes_computed']} scenes computed in this run, "
        "the rest read from the cache.",
        "",
        "| bucket | scenes | difficulty range | showcase |",
        "|---|---:|---|---|",
    ]
    for b, key in lid["showcase"].items():
        members = [x for x in sc if x["bucket"] == b]
        d = [x["difficulty"] for x in members]
        lines.append(f"| {b} | {len(members)} | {min(d):.3f} - {max(d):.3f} | "
                     f"{key.replace('_', '/')} |")
    lines += [""]
    lines += _planning_md(lid, f"### Planning: aggregate over {len(sc)} scenes", "### Targets")
    if "stereo" in doc["planning"]:
        st = doc["planning"]["stereo"]
        lines += [
            "### Planning with stereo input",
            "",
            f"The same study on the stereo BEVs of the same scenes ({len(st['scenes'])} of "
            f"{len(sc)} have a stereo pair; buckets as for the lidar input); `input` is now the "
            "stereo BEV with unknown = free, `inpainted` its completion; GT as above.",
            "",
        ]
        lines += _planning_md(st, "#### Stereo: aggregate", "#### Stereo: targets")

    return lines


def _per_scene_md(doc: Mapping) -> list[str]:
    """The method's Table 1 for each showcase scene and start mode."""
    lid = doc["planning"]["lidar"]
    sc = lid["scenes"]
    lines = ["### Per-scene tables (the method's Table 1)", "",
              "Each column over its own trials, as the method reports: mean (std) over the trials "
              "that reached the goal.", ""]
    frames = {x["sequence"] + "_" + x["frame"]: x for x in sc}
    for b, key in lid["showcase"].items():
        for mode in ("fixed", "random"):
            summ = {c: _summary(d) for c, d in lid["per_scene"][key][mode].items()}
            title = (f"{b.capitalize()} scene {key.replace('_', '/')} (difficulty "
                     f"{frames[key]['difficulty']:.3f}), {_MODE_TITLE[mode]}")
            lines += [markdown_table(summ, title).replace("### ", "#### ", 1)]

    return lines


def _trust_md(doc: Mapping) -> list[str]:
    """The trust-aware cost model and its search on training scenes."""
    s = doc["settings"]
    lam = doc["lambda"]
    lethal = s.get("lethal_p")
    lines = [
        "### Trust-aware planning",
        "",
        "Ours (`inpainted`): observed obstacles are lethal"
        + (f", and imagined cells with obstacle probability p >= {lethal:g}" if lethal else
           "; imagined cells never are")
        + ". An imagined cell costs 1 + lambda * p (linear), 1 + lambda * -log(1 - p) "
        "(log-odds) or 1 + lambda * max(0, 2p - 1) (hinge) per unit of move length; observed free cells and cells outside the hull cost "
        "1. So whenever the baseline's map has a path, ours has one. Sensing resets seen free "
        "cells to cost 1 and makes seen obstacles lethal; replanning triggers as for the other "
        "columns (a lethal cell on the path). "
        f"Cost model: {lam['chosen']} ({lam['source']}).",
        "",
    ]
    if lam["means"]:
        n = len(lam["scenes"])
        lines += [
            f"Search on {n} training scenes (the same quantile rule on sequences "
            f"{_lambda_sequences(doc)}), "
            f"{s['train_trials']} trials per start mode: mean over scenes of the path steps over "
            "trials reached under every candidate.",
            "",
            "| cost model | path steps |",
            "|---|---:|",
            *(f"| {k}{' (chosen)' if k == lam['chosen'] else ''} | {v:.2f} |"
              for k, v in sorted(lam["means"].items(), key=_candidate_order)),
            "",
        ]

    return lines


def _figures_md(doc: Mapping, img_prefix: str) -> list[str]:
    """Figures 4 and 5 with their captions."""
    figs = doc["figures"]
    lines = ["### Figures", ""]
    if "fig4" in figs:
        cols = ("lidar input (white: inpaint mask) | inpainted | stereo input | inpainted | "
                "ground truth the robot drives over" if figs.get("fig4_stereo") else
                "lidar input (white: inpaint mask) | inpainted | ground truth the robot drives "
                "over (stereo columns: " + doc["stereo"]["reason"] + ")")
        lines += [
            f"![Figure 4]({img_prefix}/{figs['fig4']})",
            "",
            f"Figure 4 layout: columns {cols}; rows per scene (easy, medium, hard): semantic, "
            "then obstacles (dark obstacle, cream free, light grey unknown).",
            "",
        ]
    if "fig5" in figs:
        lines += [
            f"![Figure 5]({img_prefix}/{figs['fig5']})",
            "",
            "Figure 5: one fixed-start trial per showcase scene (the trial reached on every "
            "map whose baseline drive is longest relative to the GT drive), driven on the "
            "input, inpainted (trust-aware: only its lethal cells are drawn), argmax and GT "
            "beliefs: red the driven path (orange where it failed), magenta the "
            "obstacles discovered while driving, teal the start, blue the goal.",
            "",
        ]
    return lines


def _timing_md(doc: Mapping) -> list[str]:
    """Stage timings and the one-hour target."""
    s = doc["settings"]
    t = doc["timing_s"]
    lines = ["### Timing", "", "| stage | seconds |", "|---|---:|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in t.items()]
    if not doc.get("quick"):
        lines += ["", f"Target: a full run under an hour on this machine: "
                  f"{_met(t['total'] < 3600)} ({t['total'] / 60:.1f} min, "
                  + (f"{doc['backend']})." if "backend" in doc
                     else f"{s['jobs']} worker processes).")]
    return lines


def section_markdown(doc: Mapping, img_prefix: str = "img") -> str:
    """The ``## Reproduction`` section from a results document (``reproduce``'s return)."""
    lines = [
        *_intro_md(doc),
        *_inpainting_md(doc),
        *_scenes_md(doc),
        *_per_scene_md(doc),
        *_trust_md(doc),
        *_figures_md(doc, img_prefix),
        *_timing_md(doc),
    ]
    return "\n".join(lines).rstrip() + "\n"


def replace_section(text: str, heading: str, body: str) -> str:
    """Replace the section that starts at the line ``heading`` and runs to the next heading of
    the same or a higher level (or the end) with ``body``; append it when absent."""
    level = len(heading) - len(heading.lstrip("#"))
    lines = text.splitlines(keepends=True)

    def is_stop(line: str) -> bool:
        stripped = line.lstrip("#")
        n = len(line) - len(stripped)
        return 0 < n <= level and stripped.startswith(" ")

    start = next((i for i, ln in enumerate(lines) if ln.rstrip() == heading), None)
    body = body.rstrip("\n") + "\n"
    if start is None:
        head = text.rstrip("\n")
        return (head + "\n\n" if head else "") + body
    end = next((i for i in range(start + 1, len(lines)) if is_stop(lines[i])), len(lines))
    tail = "".join(lines[end:])
    return "".join(lines[:start]) + body + ("\n" + tail if tail else "")


def update_section(path: Path, heading: str, body: str) -> None:
    """Replace (or add) one section of a shared Markdown file in place, atomically, under an
    advisory lock so two writers of different sections do not lose each other's edits."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = path.parent / f".{path.name}.lock"
    with lock.open("a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            old = path.read_text() if path.exists() else "# Results\n"
            atomic_write_text(path, replace_section(old, heading, body))
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
