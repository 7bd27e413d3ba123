"""Geometry decides obstacles where segmenter labels are wrong: a road the segmenter calls
"car" is free again, and the goal on it is planned to."""

from __future__ import annotations

import numpy as np
import pytest

from perception.errors import InputError
from perception.grid import DEFAULT_GRID as G
from perception.io import kitti_image_size
from planning.pipeline import LidarInput, Models, PlanQuery, Timer, UnknownMode, plan
from service.request import default_calib
from tests.service.conftest import tiny_scan

CAR = 1


class AllCar:
    """A segmenter that labels every pixel "car" (what the synthetic-only segmenter did on
    real photos beyond ~12 m)."""

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        return np.full(rgb.shape[:2], CAR, np.uint8)


def _input() -> LidarInput:
    points, _ = tiny_scan()
    calib = default_calib()
    w, h = kitti_image_size(calib.focal)
    return LidarInput(points=points, point_train=None, left=np.zeros((h, w, 3), np.uint8),
                      pixel_train=None, calib=calib, image_size=(w, h))


@pytest.mark.parametrize("geometry", ["auto", "off"])
def test_ground_labelled_car_is_free_with_geometry(geometry: str) -> None:
    models = Models(segmenter=AllCar(), segmenter_error=None, geometry=geometry)
    query = PlanQuery(goal=(30.0, -3.0), unknown=UnknownMode.FREE)
    if geometry == "off":
        with pytest.raises(InputError) as err:
            plan(_input(), query, models, G, Timer())
        assert err.value.field == "goal" and "observed obstacle (car)" in err.value.reason
        return
    out = plan(_input(), query, models, G, Timer())
    assert out.path is not None
    note = next(n for n in out.notes if n.startswith("labels and geometry disagreed"))
    # Lidar keeps geometry's verdict: thousands of road cells freed.
    assert "(now free)" in note and "now unknown" not in note
    assert int(note.split(" on ")[1].split(" ")[0]) > 1000
    # The wall at x = 25 m (points standing up to 2.2 m) stays an obstacle.
    r, c = G.xy_to_cell(np.array(25.1), np.array(3.5))
    assert out.occupied[int(r), int(c)]
