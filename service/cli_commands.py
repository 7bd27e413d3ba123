"""``imagine serve`` (the HTTP service under uvicorn) and ``imagine client`` (the batch client)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from service.cli import CliError

# perception.io.decode.LabelsFormat values, spelled out so that the parser does not import
# the decoders (cv2, PIL); tests/service/test_client_cli.py checks they agree.
LABELS_FORMATS: tuple[str, ...] = ("kitti_raw", "cityscapes_train", "kitti_rgb", "cityscapes_rgb")

__all__ = ["register"]


def _positive(kind: type, minimum: float):  # noqa: ANN202 - argparse type factory
    def parse(text: str):  # noqa: ANN202
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {text}")
        return value

    return parse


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
        help="run the HTTP service (POST /plan, /healthz, /readyz, /version, /docs)",
        description="Start the FastAPI service under uvicorn. Models load once at start-up.",
    )
    serve.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    serve.add_argument("--port", type=_positive(int, 1), default=8000, help="TCP port (8000)")
    serve.add_argument(
        "--workers",
        type=_positive(int, 1),
        default=1,
        help="plans computed at the same time, in a thread pool (default 1); scale out "
        "with more replicas behind a load balancer",
    )
    serve.add_argument(
        "--queue",
        type=_positive(int, 0),
        default=8,
        help="requests that may wait for a worker; beyond that the service answers 503 with "
        "Retry-After (default 8)",
    )
    serve.add_argument(
        "--weights",
        type=Path,
        default=None,
        help="inpainting checkpoint (default inpaint.pt in $IMAGINE_WEIGHTS_DIR, else in "
        "weights/; if that is absent the "
        "service runs and refuses unknown=inpaint with 503)",
    )
    serve.add_argument(
        "--seg-weights",
        type=Path,
        default=None,
        help="DeepLabv3+ checkpoint for images sent without labels; backbone, classes "
        "(20 SemanticKITTI or 19 Cityscapes) and input scale are read from the file "
        "(default segmenter.pt in $IMAGINE_WEIGHTS_DIR, else in weights/, when present)",
    )
    serve.add_argument(
        "--no-segmenter",
        action="store_true",
        help="load no segmentation model: images must come with per-pixel labels",
    )
    serve.add_argument("--device", default="cpu", help="torch device: cpu or cuda (cpu)")
    serve.add_argument(
        "--stereo",
        choices=("sgbm", "psmnet"),
        default="sgbm",
        help="disparity backend: OpenCV SGBM, no weights (default), or PSMNet (--psmnet)",
    )
    serve.add_argument(
        "--psmnet",
        type=Path,
        default=None,
        help="PSMNet checkpoint for --stereo psmnet (the released format); if the file is "
        "missing the service runs and answers stereo requests with 503 naming it",
    )
    serve.add_argument(
        "--geometry",
        choices=("auto", "on", "off"),
        default="auto",
        help="ground-model obstacles overruling labels: auto = for segmenter labels (default), "
        "on, off",
    )
    serve.add_argument(
        "--psmnet-align-corners",
        choices=("true", "false"),
        default="true",
        help="true for the 2018 PSMNet releases (default), false for torch >= 1.x trainings",
    )
    serve.add_argument(
        "--torch-threads",
        type=_positive(int, 0),
        default=1,
        help="torch intra-op threads (default 1: scale with --workers and replicas; 2 threads "
        "on 2 busy cores made inpainting ~8x slower); 0 = torch's default",
    )
    serve.add_argument(
        "--max-upload-mb",
        type=_positive(float, 0.001),
        default=20.0,
        help="size limit per uploaded file in MB; larger files get 413 (20)",
    )
    serve.add_argument(
        "--request-timeout",
        type=_positive(float, 0.001),
        default=10.0,
        help="seconds a POST /plan may take once its upload is received, queue included; then "
        "504 and the worker abandons the job at its next stage (10)",
    )
    serve.add_argument(
        "--max-stereo-mpx",
        type=_positive(float, 0.001),
        default=4.0,
        help="largest stereo / segmentation image in megapixels, larger is 422 (4)",
    )
    serve.add_argument(
        "--max-parsing",
        type=_positive(int, 1),
        default=None,
        help="POST /plan requests accepted at once, uploads included (default workers + queue "
        "+ 2); more get 503 before their body is read",
    )
    serve.add_argument(
        "--log-level",
        choices=("critical", "error", "warning", "info", "debug"),
        default="info",
        help="uvicorn log level (info)",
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
        "--concurrency", type=_positive(int, 1), default=4, help="requests in flight (4)"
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
        "--retries", type=_positive(int, 0), default=6,
        help="retries on 503 / connection errors (default 6)",
    )  # fmt: skip
    client.add_argument(
        "--timeout", type=_positive(float, 0.1), default=120.0, help="seconds per request (120)"
    )
    client.set_defaults(func=run_client_cmd)


def run_serve(args: argparse.Namespace) -> int:
    import logging

    import uvicorn

    from service.app import create_app
    from service.settings import ServiceSettings

    if args.no_segmenter and args.seg_weights is not None:
        raise CliError("--seg-weights and --no-segmenter contradict each other: give one")
    if args.psmnet is not None and args.stereo != "psmnet":
        raise CliError("--psmnet is only used with --stereo psmnet")
    for flag, path in (("--weights", args.weights), ("--seg-weights", args.seg_weights)):
        if path is not None and not path.is_file():
            raise CliError(f"{flag} {path}: no such file")
    settings = ServiceSettings(
        weights=args.weights,
        require_weights=args.weights is not None,
        seg_weights=args.seg_weights,
        segmenter=not args.no_segmenter,
        device=args.device,
        workers=args.workers,
        queue=args.queue,
        max_upload_mb=args.max_upload_mb,
        torch_threads=args.torch_threads or None,
        request_timeout_s=args.request_timeout,
        max_stereo_mpx=args.max_stereo_mpx,
        max_parsing=args.max_parsing,
        stereo=args.stereo,
        psmnet=args.psmnet,
        psmnet_align_corners=args.psmnet_align_corners == "true",
        geometry=args.geometry,
    )
    # The service's own messages (model loading) in uvicorn's style, at uvicorn's level.
    logging.basicConfig(
        level=args.log_level.upper(), format="%(levelname)s:     %(name)s: %(message)s"
    )
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level)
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
