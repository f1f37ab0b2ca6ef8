"""Scoring the localizers and the baselines beside them (pure numpy; scipy's k-d tree).

- :func:`pose_errors`: planar position error (m) and wrapped heading error (deg);
  :func:`wrong_landmark`: the prediction lies closer to another landmark than the true one;
- :func:`pixel_knn`: a k-nearest-neighbour lookup in downsampled, per-image normalised
  pixel space (no training at all): the mean pose of the k most similar training frames;
- :func:`mean_pose`: one constant answer, the training poses' mean position and circular
  mean heading (what a localizer that ignores its image scores);
- :func:`pose_oracle`: the label of the nearest training *pose* (it knows the answer and
  looks up the closest example), the floor any lookup of the training set can reach; its
  distance is each frame's novelty (how far it lies from everything trained on);
- :func:`error_statistics` per group (condition x method x seed) and
  :func:`over_seeds`: mean and standard deviation over seeds.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

STAT_COLUMNS = ("median_position_m", "p75_position_m", "p90_position_m", "mean_position_m",
                "median_orientation_deg", "p75_orientation_deg", "p90_orientation_deg",
                "mean_orientation_deg", "wrong_landmark_rate")


def wrap(a: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * np.asarray(a, float)))


def pose_errors(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error (m) and absolute wrapped heading error (deg) of poses (N, 3)."""
    pred, true = np.asarray(pred, float), np.asarray(true, float)
    return (np.hypot(pred[:, 0] - true[:, 0], pred[:, 1] - true[:, 1]),
            np.degrees(np.abs(wrap(pred[:, 2] - true[:, 2]))))


def wrong_landmark(pred: np.ndarray, landmark: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Whether each predicted position lies closer to another landmark than to ``landmark``."""
    d = np.hypot(pred[:, None, 0] - centres[None, :, 0], pred[:, None, 1] - centres[None, :, 1])
    return d.argmin(axis=1) != np.asarray(landmark)


def pixel_features(images: np.ndarray, size: int, rows: np.ndarray | None = None, chunk: int = 2048
                   ) -> np.ndarray:
    """Frames (N, H, W, 3) uint8 (``rows`` of them: a memory map is read a chunk at a
    time) -> (n, size*size*3) float32: area-downsampled to ``size`` x ``size`` (block
    means; H and W cropped to multiples), then per image zero mean and unit norm (so
    brightness and contrast changes do not count)."""
    rows = np.arange(len(images)) if rows is None else np.asarray(rows)
    h, w = images.shape[1:3]
    size = min(size, h, w)
    bh, bw = h // size, w // size
    out = np.empty((len(rows), size * size * 3), np.float32)
    for i in range(0, len(rows), chunk):
        x = np.asarray(images[rows[i:i + chunk], :size * bh, :size * bw], np.float32)
        x = x.reshape(len(x), size, bh, size, bw, 3).mean(axis=(2, 4)).reshape(len(x), -1)
        x -= x.mean(axis=1, keepdims=True)
        x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-6)
        out[i:i + len(x)] = x
    return out


def pixel_knn(train: np.ndarray, train_poses: np.ndarray, query: np.ndarray, k: int,
              chunk: int = 1024) -> np.ndarray:
    """Poses (M, 3) of ``query`` features: the mean position and circular-mean heading of
    the ``k`` training features most similar (cosine) to each; ties broken by index."""
    k = min(k, len(train))  # argpartition with kth = len - 1 keeps every row
    out = np.empty((len(query), 3))
    for i in range(0, len(query), chunk):
        sim = query[i:i + chunk] @ train.T
        nn = np.argpartition(-sim, k - 1, axis=1)[:, :k]
        p = train_poses[nn]  # (m, k, 3)
        out[i:i + len(sim), :2] = p[..., :2].mean(axis=1)
        out[i:i + len(sim), 2] = np.arctan2(np.sin(p[..., 2]).mean(axis=1), np.cos(p[..., 2]).mean(axis=1))
    return out


def mean_pose(train_poses: np.ndarray, n: int) -> np.ndarray:
    """``n`` copies (n, 3) of the training poses' mean position and circular-mean heading."""
    p = np.asarray(train_poses, float)
    mean = [p[:, 0].mean(), p[:, 1].mean(), np.arctan2(np.sin(p[:, 2]).mean(), np.cos(p[:, 2]).mean())]
    return np.tile(mean, (n, 1))


def _pose_embedding(poses: np.ndarray, heading_length_m: float) -> np.ndarray:
    """(x, y, L cos theta, L sin theta): Euclidean distance ~ position + L x heading (rad)."""
    p = np.asarray(poses, float)
    return np.column_stack([p[:, 0], p[:, 1], heading_length_m * np.cos(p[:, 2]),
                            heading_length_m * np.sin(p[:, 2])])


def pose_oracle(train_poses: np.ndarray, query_poses: np.ndarray, heading_length_m: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """The nearest training pose (M, 3) of each query pose and its distance (M,), in the
    metric ``sqrt(dx^2 + dy^2 + (2 L sin(dtheta / 2))^2)`` (metres; L m per radian)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(_pose_embedding(train_poses, heading_length_m))
    dist, idx = tree.query(_pose_embedding(query_poses, heading_length_m))
    return np.asarray(train_poses)[idx], dist


def error_statistics(errors: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    """Median / p75 / p90 / mean position and heading errors, wrong-landmark rate and frame
    count per group of ``errors`` (columns ``position_m``, ``orientation_deg``,
    ``wrong_landmark``)."""
    g = errors.groupby(by, sort=False, dropna=False)
    q = lambda col, p: g[col].quantile(p)  # noqa: E731
    return pd.DataFrame({
        "median_position_m": q("position_m", 0.5), "p75_position_m": q("position_m", 0.75),
        "p90_position_m": q("position_m", 0.9), "mean_position_m": g["position_m"].mean(),
        "median_orientation_deg": q("orientation_deg", 0.5),
        "p75_orientation_deg": q("orientation_deg", 0.75), "p90_orientation_deg": q("orientation_deg", 0.9),
        "mean_orientation_deg": g["orientation_deg"].mean(),
        "wrong_landmark_rate": g["wrong_landmark"].mean(), "frames": g.size()}).reset_index()


def over_seeds(stats: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    """Per group of ``by``: the mean over seeds of every statistic, its standard
    deviation (``<stat>_sd``, ddof 1; blank for one seed) and the seed count."""
    g = stats.groupby(by, sort=False, dropna=False)
    mean = g[list(STAT_COLUMNS)].mean()
    sd = g[list(STAT_COLUMNS)].std(ddof=1).add_suffix("_sd")
    out = pd.concat([mean, sd], axis=1)
    out["seeds"] = g.size()
    out["frames"] = g["frames"].first()
    return out.reset_index()
