"""``imagine --help`` stays fast: building the parser imports no heavy library."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "open3d", "numba")

# Run in a fresh interpreter: this test process has long imported all of them.
_PROBE = """
import contextlib, io, json, sys
from service.cli import build_parser
parser = build_parser()
with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):
    parser.parse_args(["--help"])
heavy = [m for m in {heavy!r} if m in sys.modules]
print(json.dumps({{"heavy": heavy, "help": out.getvalue()}}))
"""


def test_building_the_parser_and_help_import_no_heavy_library() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE.format(heavy=HEAVY)],
        cwd=ROOT, capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert doc["heavy"] == []
    # Laziness must not lose a subcommand.
    for command in ("serve", "client", "synth", "train", "eval-planning", "reproduce",
                    "eval-stereo", "train-seg", "dataset"):  # fmt: skip
        assert command in doc["help"]
