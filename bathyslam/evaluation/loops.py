"""Loop-detection evaluation with the paper's protocol: PR curve, AP, precision/recall.

A keyframe pair is positive if the keyframes' true positions are closer than 0.5 d,
negative if further than 2 d; pairs in between are ignored.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bathyslam.compute import SerialExecutor
from bathyslam.pcss.detector import score_pairs

POSITIVE_FRACTION_OF_D = 0.5
NEGATIVE_MULTIPLE_OF_D = 2.0


def pair_labels(true_distance_m: np.ndarray, half_size_m: float) -> np.ndarray:
    """1 positive, 0 negative, -1 ignored, from true keyframe distances."""
    labels = np.full(len(true_distance_m), -1, dtype=np.int8)
    labels[true_distance_m < POSITIVE_FRACTION_OF_D * half_size_m] = 1
    labels[true_distance_m > NEGATIVE_MULTIPLE_OF_D * half_size_m] = 0
    return labels


def precision_recall(scores: np.ndarray, labels: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision, recall and thresholds, sweeping the threshold down over distinct scores. A
    pair that could not be scored (NaN) ranks last, tied with every other such pair."""
    scores = np.where(np.isnan(scores), -np.inf, scores)
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order].astype(float)
    last = np.r_[np.flatnonzero(s[1:] != s[:-1]), len(s) - 1]  # last index of each distinct score
    tp = np.cumsum(y)[last]
    fp = (last + 1) - tp
    precision = tp / (tp + fp)
    recall = tp / max(y.sum(), 1.0)
    return precision, recall, s[last]


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """AP = sum over thresholds of (recall step) x precision (step-wise, no interpolation)."""
    if labels.sum() == 0:
        return float("nan")
    p, r, _ = precision_recall(scores, labels)
    return float(np.sum(np.diff(np.r_[0.0, r]) * p))


def evaluate(scores: np.ndarray, labels: np.ndarray, threshold: float) -> dict:
    """AP, precision/recall at the threshold (score > threshold) and the best F1."""
    keep = labels >= 0
    s, y = scores[keep], labels[keep]
    out = {"pairs": int(len(s)), "positives": int(y.sum()), "negatives": int((y == 0).sum())}
    if not len(s) or y.sum() == 0:
        return out | {"ap": float("nan")}
    pred = s > threshold
    tp = int((pred & (y == 1)).sum())
    p, r, t = precision_recall(s, y)
    f1 = 2 * p * r / np.maximum(p + r, 1e-12)
    best = int(np.argmax(f1))
    return out | {
        "ap": average_precision(s, y),
        "precision_at_threshold": tp / max(int(pred.sum()), 1),
        "recall_at_threshold": tp / int(y.sum()),
        "best_f1": float(f1[best]), "best_f1_threshold": float(t[best]),
    }


def balanced_pairs(true_xy: np.ndarray, pings: np.ndarray, half_size_m: float,
                   exclude_recent_pings: int, rng: np.random.Generator, *,
                   max_per_class: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """The paper's balanced protocol: all (up to max) positive pairs and as many negatives,
    drawn from keyframe pairs further apart in time than the recent window. Returns
    (pairs (K, 2) as (earlier, later) keyframe ids, labels (K,))."""
    i, j = np.triu_indices(len(true_xy), k=1)
    far_in_time = pings[j] - pings[i] >= exclude_recent_pings
    i, j = i[far_in_time], j[far_in_time]
    labels = pair_labels(np.linalg.norm(true_xy[i] - true_xy[j], axis=1), half_size_m)
    pos, neg = np.flatnonzero(labels == 1), np.flatnonzero(labels == 0)
    n = min(len(pos), len(neg), max_per_class)
    pick = np.concatenate([np.sort(rng.choice(pos, n, replace=False)),
                           np.sort(rng.choice(neg, n, replace=False))]) if n else np.zeros(0, int)
    return np.column_stack([i[pick], j[pick]]), labels[pick]


def plot_pr(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str) -> Path:
    """One PR plot with a curve per entry {label: (scores, labels)}, written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bathyslam.outputs import atomic_path

    fig, ax = plt.subplots(figsize=(7, 5.5))
    colours = plt.get_cmap("tab20").colors
    for n, (label, (scores, labels)) in enumerate(curves.items()):
        keep = labels >= 0
        if labels[keep].sum() == 0:
            continue
        p, r, _ = precision_recall(scores[keep], labels[keep])
        ax.plot(np.r_[0.0, r], np.r_[p[0], p], color=colours[n % len(colours)],
                linestyle=("-", "--", ":")[n // len(colours) % 3],
                label=f"{label} (AP {average_precision(scores[keep], labels[keep]):.3f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def position_free_scores(features, positions: np.ndarray, pairs: np.ndarray, cfg,
                         pool=None, *, shared_as: str | None = None) -> np.ndarray:
    """Gamma of each pair with both crops shifted so their keyframes sit at x = y = 0."""
    return position_free_similarities(features, positions, pairs, cfg, pool,
                                      shared_as=shared_as).sum(axis=1)


def position_free_similarities(features, positions: np.ndarray, pairs: np.ndarray, cfg,
                               pool=None, *, shared_as: str | None = None) -> np.ndarray:
    """The six S (pairs, 6) of each pair with both crops shifted so their keyframes sit at
    x = y = 0 (what a vehicle whose DR drifted by more than d sees); `positions` (K, 3).
    `shared_as` as for `score_pairs`."""
    centre = np.tile(np.eye(4), (len(positions), 1, 1))
    centre[:, :2, 3] = -positions[:, :2]
    return score_pairs(pairs, features, cfg, pool or SerialExecutor(), shared_as=shared_as,
                       transform=None if cfg.pairing == "all_pairs" else centre)
