"""``imagine export``: the inpainting network as an ONNX model for ONNX Runtime (or any other
ONNX consumer), checked against the torch network before it is written."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register", "parse_shape"]


def parse_shape(text: str) -> tuple[int, int]:
    """argparse type: ``ROWSxCOLS`` (e.g. ``256x256``), positive integers."""
    parts = text.lower().replace(" ", "").split("x")
    try:
        rows, cols = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ROWSxCOLS like 256x256, got {text!r}") from None
    if rows < 1 or cols < 1:
        raise argparse.ArgumentTypeError(f"rows and cols must be >= 1, got {text!r}")
    return rows, cols


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        help="export the inpainting network to ONNX (for imagine serve --runtime onnx)",
        description="Export the inpainting network for one map size to an ONNX model. The file "
        "carries the network's configuration, fusion and version in its metadata, so "
        "Inpainter.load(FILE.onnx) rebuilds the whole inpainter (with the calibration of the "
        "source weights when FILE.calibration.json is beside it). The export is run on a random "
        "map and compared with the torch network before the file is written.",
    )
    p.add_argument(
        "--weights", default=None,
        help="inpainting checkpoint (default: the shipped inpaint.pt, see IMAGINE_WEIGHTS_DIR)",
    )
    p.add_argument("--format", choices=("onnx",), default="onnx", help="output format (onnx)")
    p.add_argument("--out", required=True, help="output file, e.g. inpaint.onnx")
    p.add_argument(
        "--map-shape", type=parse_shape, default=(256, 256),
        help="map size in cells the model will run on, before the weights' pooling "
        "(default 256x256: the service's grid)",
    )
    p.set_defaults(func=run_export)


def run_export(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from perception.atomic import atomic_write_bytes
    from perception.inpainting.calibration import sidecar_path
    from perception.inpainting.infer import Inpainter, default_weights
    from perception.inpainting.runtime import OnnxNetwork, export_onnx, write_onnx

    weights = Path(args.weights) if args.weights else default_weights()
    if not weights.is_file():
        raise FileNotFoundError(f"--weights {weights}: no such file")
    out = Path(args.out)
    if out.suffix != ".onnx":
        raise ValueError(f"--out {out}: the file name must end in .onnx")
    inp = Inpainter.load(weights)
    k, m = inp.pool_factor, inp.config.multiple
    rows, cols = args.map_shape
    # The working grid the Inpainter pads and pools a map of this size to.
    shape = (-(-rows // (k * m)) * m, -(-cols // (k * m)) * m)
    # torch's Module.to overloads omit the memory_format keyword its runtime accepts.
    net = inp.model.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]
    data = export_onnx(net, shape, inp.meta, inp.version)

    runner = OnnxNetwork(None, threads=None)
    runner.add(shape, data)
    x = torch.zeros((1, inp.config.in_channels, *shape))
    rng = np.random.default_rng(0)
    x[0, :20] = torch.nn.functional.one_hot(
        torch.from_numpy(rng.integers(0, 20, shape)), 20
    ).permute(2, 0, 1).float()
    with torch.inference_mode():
        want = torch.softmax(net.forward_encoded(x).refined, dim=1)[0].numpy()
    diff = float(np.abs(runner(x.numpy()) - want).max())
    if not diff < 1e-4:
        raise ValueError(f"the export differs from the torch network by {diff:.2e}: not written")
    write_onnx(out, data)
    side = sidecar_path(weights)
    if side.is_file():
        atomic_write_bytes(sidecar_path(out), side.read_bytes())
    print(
        f"wrote {out} ({len(data) / 1e6:.1f} MB): maps of {rows}x{cols} cells, working grid "
        f"{shape[0]}x{shape[1]}, weights version {inp.version}; max |difference| to torch "
        f"{diff:.1e}" + (f"; calibration copied to {sidecar_path(out)}" if side.is_file() else "")
    )
    return 0
