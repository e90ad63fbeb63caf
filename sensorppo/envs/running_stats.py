"""Running mean/variance with a leading seed axis, matching gymnasium's ``RunningMeanStd``.

gymnasium's wrappers keep one ``RunningMeanStd`` per env and update it with one sample per call; here
the K seeds' statistics are stacked so that all K updates are one vectorized numpy call. Each row is
updated only with its own env's samples, so seed k's statistics equal those of a lone wrapper.
"""

from __future__ import annotations

import numpy as np


class BatchedRunningMeanStd:
    """K independent running mean/var trackers, each of shape ``shape`` (float64, count starts at 1e-4)."""

    def __init__(self, k: int, shape: tuple[int, ...] = (), epsilon: float = 1e-4):
        self.mean = np.zeros((k, *shape), dtype=np.float64)
        self.var = np.ones((k, *shape), dtype=np.float64)
        self.count = np.full(k, epsilon, dtype=np.float64)

    def update(self, x: np.ndarray, rows: np.ndarray | None = None) -> None:
        """Update each row with one sample ``x[row]`` (``x``: ``[K, *shape]``, or ``[len(rows), *shape]``)."""
        idx = slice(None) if rows is None else rows
        mean, var, count = self.mean[idx], self.var[idx], self.count[idx]
        c = count.reshape(-1, *([1] * (mean.ndim - 1)))
        delta = x - mean
        tot = c + 1.0
        new_mean = mean + delta / tot
        # Parallel-variance formula with a batch of one sample (batch variance 0), as gymnasium does.
        m2 = var * c + np.square(delta) * c / tot
        self.mean[idx] = new_mean
        self.var[idx] = m2 / tot
        self.count[idx] = count + 1.0

    def normalize(self, x: np.ndarray, epsilon: float = 1e-8) -> np.ndarray:
        return (x - self.mean) / np.sqrt(self.var + epsilon)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count.copy()}

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        self.mean, self.var, self.count = (np.array(d[k], dtype=np.float64) for k in ("mean", "var", "count"))
