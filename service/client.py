"""The batch client: post every frame of a folder to ``POST /plan``, save the answers, report.

Folder layouts (``find_frames``):

* KITTI: ``image_2/*.png`` + ``image_3/*.png`` (stereo pairs by name), optional ``calib.txt``;
  or SemanticKITTI ``velodyne/*.bin`` + ``labels/*.label`` (scans), optional ``calib.txt``.
  A sequence holding both is sent as stereo unless ``input="lidar"``.
* flat: ``NAME_left.png`` + ``NAME_right.png`` (optional ``NAME_labels.png``, a per-pixel
  labels image in ``labels_format``), or ``NAME.bin`` + ``NAME.label``; an optional
  ``calib.txt`` beside them. A bare ``left.png`` + ``right.png`` (optional ``left_labels.png``
  or ``labels.png``) is one frame named ``stereo``: the layout of the shipped
  ``service/samples``, whose folder thus yields ``scan`` and ``stereo``.

For each frame NAME it writes ``NAME.json`` (the response, without the panel) and ``NAME.png``
(the panel), each atomically; a frame with both files is skipped, so a rerun resumes. A 503
(busy, loading, or a proxy's) is retried with exponential backoff, honouring ``Retry-After``;
so are connection errors. A 503 that names a field (a model the request needs is not loaded)
is reported at once.
Other errors are reported and the frame left undone. ``index.html`` lays out every finished
frame: input BEV, completed BEV and obstacle map with the path (the panel), status and times.
"""

from __future__ import annotations

import asyncio
import base64
import html
import json
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import httpx
from tqdm import tqdm

from perception.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text

__all__ = [
    "Frame",
    "ClientConfig",
    "FrameResult",
    "find_frames",
    "run_client",
    "write_report",
    "retry_delay",
]

_IMAGE_EXTS = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class Frame:
    """One request's files: form field -> path."""

    name: str
    files: dict[str, Path]

    @property
    def kind(self) -> str:
        return "lidar" if "scan" in self.files else "stereo"


@dataclass(frozen=True)
class ClientConfig:
    """How to post: server URL, plan parameters, concurrency and retry policy."""

    url: str
    goal: str = "30,0"
    start: str | None = None
    unknown: Literal["inpaint", "free", "occupied"] = "inpaint"
    concurrency: int = 4
    retries: int = 6
    backoff_s: float = 0.5
    max_backoff_s: float = 30.0
    timeout_s: float = 120.0
    labels_format: str = "kitti_raw"


@dataclass
class FrameResult:
    name: str
    ok: bool
    skipped: bool = False
    error: str | None = None
    attempts: int = 0
    summary: dict = field(default_factory=dict)


def _by_stem(folder: Path, exts: tuple[str, ...]) -> dict[str, Path]:
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in exts}


def find_frames(root: Path, input: Literal["auto", "stereo", "lidar"] = "auto") -> list[Frame]:
    """Every frame under ``root`` (see the module docstring), sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise NotADirectoryError(f"{root}: not a directory")
    calib = root / "calib.txt"
    extra = {"calib": calib} if calib.is_file() else {}
    frames: list[Frame] = []
    has_stereo = (root / "image_2").is_dir() and (root / "image_3").is_dir()
    has_lidar = (root / "velodyne").is_dir() and (root / "labels").is_dir()
    if has_stereo and input in ("auto", "stereo"):
        left = _by_stem(root / "image_2", _IMAGE_EXTS)
        right = _by_stem(root / "image_3", _IMAGE_EXTS)
        for name in sorted(left.keys() & right.keys()):
            frames.append(Frame(name, {"left": left[name], "right": right[name], **extra}))
    elif has_lidar and input in ("auto", "lidar"):
        scans = _by_stem(root / "velodyne", (".bin",))
        labels = _by_stem(root / "labels", (".label",))
        for name in sorted(scans.keys() & labels.keys()):
            frames.append(Frame(name, {"scan": scans[name], "labels": labels[name], **extra}))
    elif not (has_stereo or has_lidar):
        files = {p.name: p for p in root.iterdir() if p.is_file()}
        for _, path in sorted(files.items()):
            stem, suffix = path.stem, path.suffix.lower()
            if input != "lidar" and suffix in _IMAGE_EXTS and (
                stem == "left" or stem.endswith("_left")
            ):
                prefix = stem[: -len("left")]  # "NAME_", or "" for a bare left.png
                right_file = next((files[prefix + "right" + e] for e in _IMAGE_EXTS
                                   if prefix + "right" + e in files), None)  # fmt: skip
                if right_file is None:
                    continue
                f = {"left": path, "right": right_file, **extra}
                label_names = [prefix + "labels.png"] if prefix else ["left_labels.png",
                                                                      "labels.png"]
                label = next((files[n] for n in label_names if n in files), None)
                if label is not None:
                    f["labels"] = label
                frames.append(Frame(prefix[:-1] if prefix else "stereo", f))
            elif input != "stereo" and suffix == ".bin" and stem + ".label" in files:
                frames.append(Frame(stem, {"scan": path, "labels": files[stem + ".label"],
                                           **extra}))  # fmt: skip
    if not frames:
        raise ValueError(
            f"{root}: no frames found (expected image_2/ + image_3/, velodyne/ + labels/, "
            "NAME_left.png + NAME_right.png, or NAME.bin + NAME.label)"
        )
    return sorted(frames, key=lambda f: f.name)


def retry_delay(attempt: int, retry_after: str | None, cfg: ClientConfig) -> float:
    """Seconds to wait before retry ``attempt`` (1-based): Retry-After when the server sent
    one, else exponential backoff with jitter, capped at ``cfg.max_backoff_s``."""
    if retry_after is not None:
        try:
            return min(max(float(retry_after), 0.0), cfg.max_backoff_s)
        except ValueError:
            pass
    base = min(cfg.backoff_s * 2 ** (attempt - 1), cfg.max_backoff_s)
    return base * random.uniform(0.5, 1.0)


def _outputs(out: Path, name: str) -> tuple[Path, Path]:
    return out / f"{name}.json", out / f"{name}.png"


def _summary(body: dict) -> dict:
    path = body.get("path") or {}
    return {
        "status": body.get("status"),
        "input": body.get("input"),
        "unknown": body.get("unknown"),
        "length_m": path.get("length_m"),
        "total_ms": (body.get("timings_ms") or {}).get("total"),
        "model": (body.get("model") or {}).get("name"),
    }


async def _post_frame(
    client: httpx.AsyncClient, frame: Frame, cfg: ClientConfig, out: Path
) -> FrameResult:
    data = {"goal": cfg.goal, "unknown": cfg.unknown, "include": "panel"}
    if cfg.start:
        data["start"] = cfg.start
    if "labels" in frame.files and frame.kind == "stereo":
        data["labels_format"] = cfg.labels_format
    payload = {k: (p.name, p.read_bytes()) for k, p in frame.files.items()}
    result = FrameResult(frame.name, ok=False)
    for attempt in range(1, cfg.retries + 2):
        result.attempts = attempt
        try:
            resp = await client.post(cfg.url.rstrip("/") + "/plan", data=data, files=payload)
        except httpx.TransportError as exc:
            result.error = f"{type(exc).__name__}: {exc}"
            retry_after = None
        else:
            if resp.status_code == 200:
                body = resp.json()
                panel = base64.b64decode(body.pop("panel_png") or "")
                json_path, png_path = _outputs(out, frame.name)
                atomic_write_bytes(png_path, panel)
                atomic_write_json(json_path, body)  # last: its presence marks the frame done
                result.ok, result.error, result.summary = True, None, _summary(body)
                return result
            err: dict = {}
            try:
                err = resp.json().get("error", {}) or {}
                result.error = f"{resp.status_code} {err.get('field')}: {err.get('reason')}"
            except (ValueError, AttributeError):
                result.error = f"{resp.status_code}: {resp.text[:200]}"
            # A 503 naming a field (e.g. unknown=inpaint without a loaded model) will not pass
            # by waiting; a busy or still-loading service (or a proxy) names none.
            if resp.status_code != 503 or err.get("field"):
                return result
            retry_after = resp.headers.get("retry-after")
        if attempt <= cfg.retries:
            await asyncio.sleep(retry_delay(attempt, retry_after, cfg))
    return result


async def _run(
    frames: list[Frame],
    cfg: ClientConfig,
    out: Path,
    transport: httpx.AsyncBaseTransport | None,
) -> list[FrameResult]:
    sem = asyncio.Semaphore(cfg.concurrency)
    limits = httpx.Limits(max_connections=cfg.concurrency)
    async with httpx.AsyncClient(
        timeout=cfg.timeout_s, limits=limits, transport=transport
    ) as client:

        async def one(frame: Frame) -> FrameResult:
            async with sem:
                return await _post_frame(client, frame, cfg, out)

        tasks = [asyncio.create_task(one(f)) for f in frames]
        results = []
        with tqdm(total=len(tasks), desc="frames", unit="frame") as bar:
            for fut in asyncio.as_completed(tasks):
                res = await fut
                results.append(res)
                bar.update(1)
                if not res.ok:
                    bar.write(f"{res.name}: {res.error}")
    return results


def run_client(
    frames: list[Frame],
    cfg: ClientConfig,
    out: Path,
    transport: httpx.AsyncBaseTransport | None = None,
) -> list[FrameResult]:
    """Post the frames not done yet, write the outputs and ``index.html`` -> every result.

    ``transport`` replaces httpx's network transport (tests inject failures with it)."""
    if cfg.concurrency < 1:
        raise ValueError(f"concurrency must be >= 1, got {cfg.concurrency}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    todo, results = [], []
    for f in frames:
        json_path, png_path = _outputs(out, f.name)
        if json_path.is_file() and png_path.is_file():
            body = json.loads(json_path.read_text(encoding="utf-8"))
            results.append(FrameResult(f.name, ok=True, skipped=True, summary=_summary(body)))
        else:
            todo.append(f)
    if todo:
        results += asyncio.run(_run(todo, cfg, out, transport))
    results.sort(key=lambda r: r.name)
    write_report(out, results)
    return results


def write_report(out: Path, results: list[FrameResult]) -> Path:
    """``out/index.html``: one row per frame with its panel (relative links)."""
    rows = []
    for r in results:
        s = r.summary
        if r.ok:
            length = f"{s['length_m']:.1f} m" if s.get("length_m") is not None else "-"
            ms = f"{s['total_ms']:.0f} ms" if s.get("total_ms") is not None else "-"
            info = (f"{html.escape(str(s.get('status')))}<br>{length}<br>{ms}<br>"
                    f"{html.escape(str(s.get('input')))}, unknown={html.escape(str(s.get('unknown')))}")  # fmt: skip
            cell = f'<img src="{html.escape(r.name)}.png" alt="{html.escape(r.name)}">'
        else:
            info = f'<span class="err">{html.escape(r.error or "failed")}</span>'
            cell = ""
        rows.append(f"<tr><th>{html.escape(r.name)}</th><td>{info}</td><td>{cell}</td></tr>")
    done = sum(r.ok for r in results)
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>planning-by-imagining: {done}/{len(results)} frames</title>
<style>body{{font-family:sans-serif}} td,th{{vertical-align:top;padding:4px;text-align:left}}
img{{max-width:100%}} .err{{color:#b00}}</style></head>
<body><h1>{done} of {len(results)} frames planned</h1>
<p>Each panel: input BEV | completed BEV | obstacle map with the A* path (start teal, goal
blue).</p>
<table><tr><th>frame</th><th>result</th><th>input BEV | completed BEV | obstacles + path</th></tr>
{chr(10).join(rows)}
</table></body></html>
"""
    path = Path(out) / "index.html"
    atomic_write_text(path, page)
    return path
