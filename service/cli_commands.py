"""``imagine serve`` (the HTTP service under uvicorn) and ``imagine client`` (the batch client)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from perception.cli_util import CliError, at_least

# perception.io.decode.LabelsFormat values, spelled out so that the parser does not import
# the decoders (cv2, PIL); tests/service/test_client_cli.py checks they agree.
LABELS_FORMATS: tuple[str, ...] = ("kitti_raw", "cityscapes_train", "kitti_rgb", "cityscapes_rgb")

if TYPE_CHECKING:
    from service.settings import ServiceSettings

__all__ = ["register", "settings_from_args"]


class _DeprecatedAlias(argparse.Action):
    """Stores like its replacement (same ``dest``) and says once on stderr which to use."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: object,
        option_string: str | None = None,
    ) -> None:
        print(f"imagine client: {option_string} is deprecated, use --{self.dest}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def register(sub: argparse._SubParsersAction) -> None:
    serve = sub.add_parser(
        "serve",
        help="run the HTTP service (POST /plan, /healthz, /readyz, /version, /metrics, /docs)",
        description=(
            "Start the FastAPI service under uvicorn. Models load once at start-up. Every "
            "option can also be set by an environment variable, IMAGINE_ + the setting's name "
            "in upper case (IMAGINE_WORKERS=4, IMAGINE_WEIGHTS=/models/inpaint.pt, "
            "IMAGINE_MAX_UPLOAD_MB=50, IMAGINE_LOG_FORMAT=text; shown with each option): a flag "
            "given here beats the variable, the variable beats the default."
        ),
        argument_default=argparse.SUPPRESS,  # only the flags given override the environment
    )
    serve.add_argument("--host", help="address to bind (default 127.0.0.1; IMAGINE_HOST)")
    serve.add_argument(
        "--port", type=at_least(int, 1), help="TCP port (default 8000; IMAGINE_PORT)"
    )
    serve.add_argument(
        "--workers",
        type=at_least(int, 1),
        help="plans computed at the same time, in a thread pool (default 1; IMAGINE_WORKERS); "
        "scale out with more replicas behind a load balancer",
    )
    serve.add_argument(
        "--queue",
        type=at_least(int, 0),
        help="requests that may wait for a worker; beyond that the service answers 503 with "
        "Retry-After (default 8; IMAGINE_QUEUE)",
    )
    serve.add_argument(
        "--weights",
        type=Path,
        help="inpainting checkpoint, which must then load (IMAGINE_WEIGHTS; default inpaint.pt "
        "in $IMAGINE_WEIGHTS_DIR, else in weights/; if that is absent the service runs and "
        "refuses unknown=inpaint with 503)",
    )
    serve.add_argument(
        "--seg-weights",
        type=Path,
        help="DeepLabv3+ checkpoint for images sent without labels; backbone, classes "
        "(20 SemanticKITTI or 19 Cityscapes) and input scale are read from the file "
        "(IMAGINE_SEG_WEIGHTS; default segmenter.pt in $IMAGINE_WEIGHTS_DIR, else in "
        "weights/, when present)",
    )
    serve.add_argument(
        "--no-segmenter",
        action="store_true",
        help="load no segmentation model: images must come with per-pixel labels "
        "(IMAGINE_SEGMENTER=false)",
    )
    serve.add_argument("--device", help="torch device: cpu or cuda (default cpu; IMAGINE_DEVICE)")
    serve.add_argument(
        "--runtime",
        choices=("torch", "onnx", "compile"),
        help="inference runtime of the inpainting network: torch (default), onnx (ONNX "
        "Runtime, the onnx extra; the graph is exported from the weights at start-up) or "
        "compile (torch.compile; needs a C++ compiler; compiled at warm-up) (IMAGINE_RUNTIME)",
    )
    serve.add_argument(
        "--stereo",
        choices=("sgbm", "psmnet"),
        help="disparity backend: OpenCV SGBM, no weights (default), or PSMNet (--psmnet) "
        "(IMAGINE_STEREO)",
    )
    serve.add_argument(
        "--stereo-confidence",
        choices=("on", "off", "strict"),
        help="drop unreliable disparity pixels (left-right check, depth error, disparity "
        "edges) so their cells stay unknown: strict (default; also segmenter probability "
        "< 0.7), on (the checks without the probability) or off (IMAGINE_STEREO_CONFIDENCE)",
    )
    serve.add_argument(
        "--stereo-mask",
        choices=("view", "hull"),
        help="cells a stereo map imagines: view (default) every unobserved cell of the "
        "camera's field of view, hull only those inside the observed cells' convex hull, as "
        "for a lidar scan (IMAGINE_STEREO_MASK)",
    )
    serve.add_argument(
        "--psmnet",
        type=Path,
        help="PSMNet checkpoint for --stereo psmnet (the released format); if the file is "
        "missing the service runs and answers stereo requests with 503 naming it "
        "(IMAGINE_PSMNET)",
    )
    serve.add_argument(
        "--geometry",
        choices=("auto", "on", "off"),
        help="ground-model obstacles overruling labels: auto = for segmenter labels (default), "
        "on, off (IMAGINE_GEOMETRY)",
    )
    serve.add_argument(
        "--psmnet-align-corners",
        choices=("true", "false"),
        help="true for the 2018 PSMNet releases (default), false for torch >= 1.x trainings "
        "(IMAGINE_PSMNET_ALIGN_CORNERS)",
    )
    serve.add_argument(
        "--torch-threads",
        type=at_least(int, 0),
        help="torch intra-op threads (default 1: scale with --workers and replicas; 2 threads "
        "on 2 busy cores made inpainting ~8x slower); 0 = torch's default "
        "(IMAGINE_TORCH_THREADS)",
    )
    serve.add_argument(
        "--max-upload-mb",
        type=at_least(float, 0.001),
        help="size limit per uploaded file in MB; larger files get 413 (default 20; "
        "IMAGINE_MAX_UPLOAD_MB)",
    )
    serve.add_argument(
        "--request-timeout",
        type=at_least(float, 0.001),
        help="seconds a POST /plan may take once its upload is received, queue included; then "
        "504 and the worker abandons the job at its next stage (default 10; "
        "IMAGINE_REQUEST_TIMEOUT_S)",
    )
    serve.add_argument(
        "--max-stereo-mpx",
        type=at_least(float, 0.001),
        help="largest stereo / segmentation image in megapixels, larger is 422 (default 4; "
        "IMAGINE_MAX_STEREO_MPX)",
    )
    serve.add_argument(
        "--max-parsing",
        type=at_least(int, 1),
        help="POST /plan requests accepted at once, uploads included (default workers + queue "
        "+ 2; IMAGINE_MAX_PARSING); more get 503 before their body is read",
    )
    serve.add_argument(
        "--log-level",
        choices=("critical", "error", "warning", "info", "debug"),
        help="log level of the service and uvicorn (default info; IMAGINE_LOG_LEVEL)",
    )
    serve.add_argument(
        "--log-format",
        choices=("json", "text"),
        help="json: every log line one JSON object, one access line per request with its "
        "request id, status, input kind, duration and stage timings (default); text: "
        "uvicorn-style lines (IMAGINE_LOG_FORMAT)",
    )
    serve.add_argument(
        "--no-access-log",
        action="store_true",
        help="write no access line per request (IMAGINE_ACCESS_LOG=false)",
    )
    serve.add_argument(
        "--no-metrics",
        action="store_true",
        help="record no Prometheus metrics; /metrics answers 404 (IMAGINE_METRICS=false)",
    )
    serve.set_defaults(func=run_serve)

    client = sub.add_parser(
        "client",
        help="post every stereo pair or scan of a folder to a running service",
        description=(
            "Batch client: posts each frame (KITTI image_2/ + image_3/, velodyne/ + labels/, "
            "or flat NAME_left.png/NAME_right.png, NAME.bin/NAME.label, and a bare "
            "left.png/right.png as in service/samples), writes NAME.json and "
            "NAME.png atomically, skips finished frames, retries 503, writes index.html."
        ),
    )
    client.add_argument("--url", required=True, help="service base URL, e.g. http://127.0.0.1:8000")
    inputs = client.add_mutually_exclusive_group(required=True)
    inputs.add_argument(
        "--inputs", type=Path, metavar="DIR",
        help="folder of frames to post (stereo pairs and/or scans, see above)",
    )  # fmt: skip
    # The old name: it suggested stereo pairs only, but scans are posted too. Still accepted,
    # hidden from --help, with a warning.
    inputs.add_argument("--pairs", dest="inputs", type=Path, action=_DeprecatedAlias,
                        help=argparse.SUPPRESS)  # fmt: skip
    client.add_argument("--out", type=Path, required=True, help="output folder")
    client.add_argument(
        "--concurrency", type=at_least(int, 1), default=4, help="requests in flight (4)"
    )
    client.add_argument(
        "--input",
        choices=("auto", "stereo", "lidar"),
        default="auto",
        help="which frames to send from a folder that holds both (auto: stereo first)",
    )
    client.add_argument(
        "--goal", default="30,0", help="goal 'x,y' in metres, velodyne frame (30,0: 30 m ahead)"
    )
    client.add_argument("--start", default=None, help="start 'x,y' in metres (default: sensor)")
    client.add_argument(
        "--unknown",
        choices=("inpaint", "free", "occupied"),
        default="inpaint",
        help="unknown-space policy (inpaint)",
    )
    client.add_argument(
        "--labels-format", choices=LABELS_FORMATS, default="kitti_raw",
        help="what the stereo frames' labels images hold (the service's labels_format): raw "
        "SemanticKITTI ids (kitti_raw, default), Cityscapes train ids, or either palette",
    )  # fmt: skip
    client.add_argument(
        "--retries", type=at_least(int, 0), default=6,
        help="retries on 503 / connection errors (default 6)",
    )  # fmt: skip
    client.add_argument(
        "--timeout", type=at_least(float, 0.1), default=120.0, help="seconds per request (120)"
    )
    client.set_defaults(func=run_client_cmd)


# `imagine serve` flag (argparse dest) -> (ServiceSettings field, value from the flag's value).
_SERVE_FLAGS: dict[str, tuple[str, Callable[[Any], Any]]] = {
    "host": ("host", str),
    "port": ("port", int),
    "workers": ("workers", int),
    "queue": ("queue", int),
    "weights": ("weights", Path),
    "seg_weights": ("seg_weights", Path),
    "no_segmenter": ("segmenter", lambda given: not given),
    "device": ("device", str),
    "runtime": ("runtime", str),
    "stereo": ("stereo", str),
    "stereo_confidence": ("stereo_confidence", str),
    "stereo_mask": ("stereo_mask", str),
    "psmnet": ("psmnet", Path),
    "geometry": ("geometry", str),
    "psmnet_align_corners": ("psmnet_align_corners", lambda text: text == "true"),
    "torch_threads": ("torch_threads", int),  # 0: torch's default (the settings map it)
    "max_upload_mb": ("max_upload_mb", float),
    "request_timeout": ("request_timeout_s", float),
    "max_stereo_mpx": ("max_stereo_mpx", float),
    "max_parsing": ("max_parsing", int),
    "log_level": ("log_level", str),
    "log_format": ("log_format", str),
    "no_access_log": ("access_log", lambda given: not given),
    "no_metrics": ("metrics", lambda given: not given),
}


def _source(field: str, flags: dict[str, Any]) -> str:
    """How the user set ``field``: its flag if given, else its environment variable."""
    for dest, (name, _) in _SERVE_FLAGS.items():
        if name == field and field in flags:
            return "--" + dest.replace("_", "-")
    from service.settings import ENV_PREFIX

    return ENV_PREFIX + field.upper()


def settings_from_args(args: argparse.Namespace) -> ServiceSettings:
    """The service's settings: the flags given on the command line, over the ``IMAGINE_*``
    environment, over the defaults. Naming a checkpoint (``--weights`` or ``IMAGINE_WEIGHTS``)
    makes it required: it must load, or the service does not start."""
    from pydantic import ValidationError

    from service.settings import ServiceSettings

    given = vars(args)
    flags = {name: convert(given[dest]) for dest, (name, convert) in _SERVE_FLAGS.items()
             if dest in given}  # fmt: skip
    try:
        settings = ServiceSettings(**flags)
        if settings.weights is not None and not settings.require_weights:
            settings = ServiceSettings(**flags, require_weights=True)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = str(err["loc"][0]) if err.get("loc") else "settings"
        raise CliError(f"{_source(field, flags)}: {err['msg']}") from None
    if not settings.segmenter and settings.seg_weights is not None:
        raise CliError(
            f"{_source('seg_weights', flags)} and {_source('segmenter', flags)} (--no-segmenter) "
            "contradict each other: give one"
        )
    if settings.psmnet is not None and settings.stereo != "psmnet":
        raise CliError(f"{_source('psmnet', flags)} is only used with --stereo psmnet")
    for field in ("weights", "seg_weights"):
        path = getattr(settings, field)
        if path is not None and not path.is_file():
            raise CliError(f"{_source(field, flags)} {path}: no such file")
    return settings


def run_serve(args: argparse.Namespace) -> int:
    """``imagine serve``: settings from flags and environment, logging, then uvicorn."""
    import uvicorn

    from service.app import create_app
    from service.observability import configure_logging

    settings = settings_from_args(args)
    # Every record (the service's, uvicorn's, one access line per request) through one handler
    # in the chosen format; uvicorn's own access log would repeat the access lines.
    configure_logging(settings.log_format, settings.log_level)
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=None,
        access_log=False,
    )
    return 0


def run_client_cmd(args: argparse.Namespace) -> int:
    from service.client import ClientConfig, find_frames, run_client

    frames = find_frames(args.inputs, args.input)
    cfg = ClientConfig(
        url=args.url,
        goal=args.goal,
        start=args.start,
        unknown=args.unknown,
        concurrency=args.concurrency,
        retries=args.retries,
        timeout_s=args.timeout,
        labels_format=args.labels_format,
    )
    results = run_client(frames, cfg, args.out)
    failed = [r for r in results if not r.ok]
    done = len(results) - len(failed)
    skipped = sum(r.skipped for r in results)
    print(
        f"{done}/{len(results)} frames done ({skipped} skipped as already done), "
        f"report: {args.out / 'index.html'}"
    )
    return 1 if failed else 0
