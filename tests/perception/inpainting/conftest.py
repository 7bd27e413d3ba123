"""Tiny BEV pairs for the inpainting tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from perception.atomic import atomic_save_npz


def make_world(size: int, rng: np.random.Generator) -> np.ndarray:
    """A small structured class map: road band, sidewalks, buildings, vegetation, a car."""
    w = np.full((size, size), 17, np.uint8)  # terrain
    r0 = int(rng.integers(size // 4, size // 2))
    bw = max(2, size // 6)
    w[r0 : r0 + bw] = 9  # road
    w[r0 - 2 : r0] = 11  # sidewalk
    w[r0 + bw : r0 + bw + 2] = 11
    w[: max(1, r0 - 6), size // 3 : size // 2] = 13  # building
    w[r0 + bw + 4 :, : size // 4] = 15  # vegetation
    c = int(rng.integers(0, size - 4))
    w[r0 + 1 : r0 + 3, c : c + 4] = 1  # car
    return w


def make_pair(size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    world = make_world(size, rng)
    rows, cols = np.mgrid[0:size, 0:size]
    centre = size / 2
    hull = np.abs(rows - centre) <= cols * 0.9 + 1  # a wedge from the left edge
    seen = hull & (rng.random((size, size)) < 0.4)
    inp = np.where(seen, world, 0).astype(np.uint8)
    mask = hull & (inp == 0)
    target = np.where(rng.random((size, size)) < 0.8, world, 0).astype(np.uint8)
    return {"input": inp, "mask": mask, "target": target, "target_world": world}


def write_pairs(
    root: Path, sequences: dict[str, int], size: int = 32, seed: int = 0, world: bool = True
) -> list[Path]:
    rng = np.random.default_rng(seed)
    paths = []
    for seq, n in sequences.items():
        for i in range(n):
            pair = make_pair(size, rng)
            if not world:
                pair.pop("target_world")
            meta = json.dumps({"sequence": seq, "frame": i, "grid": {"resolution": 0.2}})
            path = root / seq / f"{i:06d}.npz"
            atomic_save_npz(path, **pair, meta=np.array(meta))
            paths.append(path)
    return paths


@pytest.fixture
def tiny_pairs(tmp_path: Path) -> Path:
    """4 training pairs (sequence 00) and 2 validation pairs (sequence 10), 32 x 32."""
    root = tmp_path / "pairs"
    write_pairs(root, {"00": 4, "10": 2}, size=32)
    return root


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: one thread is faster, and steadier on a shared 2-core machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
