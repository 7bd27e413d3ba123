import numpy as np

from perception.inpainting.metrics import class_iou, confusion, mean_iou, obstacle_scores


def test_confusion_and_iou_by_hand():
    gt = np.array([9, 9, 13, 13, 0, 15])
    pred = np.array([9, 13, 13, 13, 9, 0])
    conf = confusion(pred, gt)
    assert conf.sum() == 5  # the gt-0 cell is ignored
    iou = class_iou(conf)
    assert np.isclose(iou[9 - 1], 1 / 2)  # road: tp 1, gt 2, pred 1
    assert np.isclose(iou[13 - 1], 2 / 3)  # building: tp 2, gt 2, pred 3
    assert iou[15 - 1] == 0  # vegetation left unknown
    assert np.isnan(iou[1 - 1])
    assert np.isclose(mean_iou(conf), (1 / 2 + 2 / 3 + 0) / 3)
    region = np.array([True, True, False, False, True, True])
    assert confusion(pred, gt, region).sum() == 3


def test_obstacle_scores_by_hand():
    gt = np.array([13, 13, 9, 9])  # obstacle, obstacle, free, free
    pred = np.array([15, 9, 9, 0])  # obstacle ok, wrong, free ok, unknown
    s = obstacle_scores(confusion(pred, gt))
    assert np.isclose(s["accuracy"], 2 / 4)
    assert np.isclose(s["obstacle_iou"], 1 / 2)  # tp 1, gt 2, pred 1
    assert np.isclose(s["free_iou"], 1 / 3)  # tp 1, gt 2, pred 2
