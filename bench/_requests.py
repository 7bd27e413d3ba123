"""The README's three ``POST /plan`` requests as ready multipart bodies, for bench/load.py and
bench/locustfile.py (no locust import here: importing locust patches the process for gevent).

- ``lidar``: the shipped wedge scan + its labels, goal 30,0 -> JSON plan
- ``bev``: the shipped BEV image, goal 30,0, ``format=png`` -> PNG panel
- ``stereo``: the shipped 1242 x 375 pair + labels image + calibration, goal 25,0 -> JSON plan
"""

from __future__ import annotations

import uuid
from pathlib import Path

SAMPLES = Path(__file__).resolve().parents[1] / "service" / "samples"
OCTETS, PNG = "application/octet-stream", "image/png"


def multipart(files: dict[str, tuple[str, str]], fields: dict[str, str]) -> tuple[bytes, str]:
    """``{field: (sample file name, media type)}`` and form ``fields`` -> (body, content type),
    what ``curl -F field=@file -F key=value`` sends."""
    boundary = uuid.uuid4().hex
    parts: list[bytes] = []
    for name, value in fields.items():
        head = f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n'
        parts.append(head.encode() + value.encode() + b"\r\n")
    for name, (filename, media) in files.items():
        head = (
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; '
            f'filename="{filename}"\r\nContent-Type: {media}\r\n\r\n'
        )
        parts.append(head.encode() + (SAMPLES / filename).read_bytes() + b"\r\n")
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


REQUESTS: dict[str, tuple[bytes, str]] = {
    "lidar": multipart(
        {"scan": ("scan.bin", OCTETS), "labels": ("scan.label", OCTETS)}, {"goal": "30,0"}
    ),
    "bev": multipart({"bev": ("bev.png", PNG)}, {"goal": "30,0", "format": "png"}),
    "stereo": multipart(
        {
            "left": ("left.png", PNG),
            "right": ("right.png", PNG),
            "labels": ("left_labels.png", PNG),
            "calib": ("calib.txt", "text/plain"),
        },
        {"goal": "25,0"},
    ),
}
KINDS: tuple[str, ...] = tuple(REQUESTS)
