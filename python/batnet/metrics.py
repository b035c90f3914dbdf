"""Confusion matrix and IoU, numpy only (the CI tests use it without torch)."""

from __future__ import annotations

import numpy as np


class ConfusionMatrix:
    """Accumulates `rows = ground truth, cols = prediction`; pixels labelled `ignore_id`
    (or any id >= num_classes) are left out."""

    def __init__(self, num_classes: int, ignore_id: int):
        self.n = num_classes
        self.ignore_id = ignore_id
        self.mat = np.zeros((num_classes, num_classes), dtype=np.int64)

    def update(self, gt: np.ndarray, pred: np.ndarray) -> None:
        if gt.shape != pred.shape:
            raise ValueError(f"ground truth {gt.shape} and prediction {pred.shape} differ")
        gt = gt.astype(np.int64).ravel()
        pred = pred.astype(np.int64).ravel()
        keep = (gt != self.ignore_id) & (gt >= 0) & (gt < self.n)
        idx = gt[keep] * self.n + pred[keep]
        self.mat += np.bincount(idx, minlength=self.n * self.n).reshape(self.n, self.n)

    def iou(self) -> np.ndarray:
        """Per-class IoU; NaN for a class absent from both ground truth and prediction."""
        tp = np.diag(self.mat).astype(np.float64)
        denom = self.mat.sum(0) + self.mat.sum(1) - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(denom > 0, tp / np.maximum(denom, 1), np.nan)

    def miou(self) -> float:
        return float(np.nanmean(self.iou()))

    def pixel_accuracy(self) -> float:
        total = self.mat.sum()
        return float(np.diag(self.mat).sum() / total) if total else float("nan")

    def report(self, names) -> str:
        lines = [f"mIoU {100 * self.miou():.2f}  pixel acc {100 * self.pixel_accuracy():.2f}"]
        for name, v in zip(names, self.iou()):
            lines.append(f"  {name:12s} {100 * v:6.2f}")
        return "\n".join(lines)
