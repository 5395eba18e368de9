"""Hand pose metrics, as the field computes them: pure NumPy, no I/O.

Shapes: ``F`` frames, ``J`` joints, ``T`` thresholds. Every ``*_mm`` input is in millimetres in
one common frame (handbench's canonical camera frame; distances do not depend on the frame as
long as ground truth and prediction share it).

The definitions follow the community evaluation of xinghaochen/awesome-hand-pose-estimation
(``evaluation/src/compute_error.py``), which is how the NYU, ICVL and MSRA numbers in papers are
produced:

- error of joint j in frame f: the Euclidean distance ``||pred[f, j] - gt[f, j]||`` in mm;
- mean joint error: the mean over all frames and joints;
- success rate at threshold t: the fraction of items whose error is ``<= t``, for
  t = 0, 1, ..., 84 mm, where an item is, per mode:

  * ``max-frame``: a frame, scored by its worst joint (the curve papers plot),
  * ``mean-frame``: a frame, scored by its mean joint error,
  * ``joint``: a joint of a frame (all F x J errors pooled).

Example:
    >>> gt = np.zeros((2, 2, 3))
    >>> pred = np.array([[[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]], [[0.0, 0.0, 30.0], [1.0, 0.0, 0.0]]])
    >>> errors = joint_errors(gt, pred)
    >>> errors.tolist()
    [[5.0, 0.0], [30.0, 1.0]]
    >>> float(mean_error(errors))
    9.0
    >>> success_curve(errors, "max-frame", thresholds=[4, 5, 29, 30]).tolist()
    [0.0, 0.5, 0.5, 1.0]
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Success-curve thresholds in mm: 0, 1, ..., 84 (``np.arange(0, 85, 1)`` in the community code).
THRESHOLDS_MM: np.ndarray = np.arange(0, 85, dtype=np.float64)

#: The three success-curve modes, in the order they are reported.
MODES: tuple[str, ...] = ("max-frame", "mean-frame", "joint")


def joint_errors(gt_mm: np.ndarray, pred_mm: np.ndarray) -> np.ndarray:
    """Per-joint Euclidean errors.

    Args:
        gt_mm: (F, J, 3) ground truth in mm.
        pred_mm: (F, J, 3) prediction in mm, same frame and joint order.

    Returns:
        (F, J) float64 errors in mm.

    Raises:
        ValueError: when the shapes differ or are not (F, J, 3).
    """
    gt_mm = np.asarray(gt_mm)
    pred_mm = np.asarray(pred_mm)
    if gt_mm.ndim != 3 or gt_mm.shape[-1] != 3:
        raise ValueError(f"ground truth must be (F, J, 3), got {gt_mm.shape}")
    if pred_mm.shape != gt_mm.shape:
        raise ValueError(f"prediction shape {pred_mm.shape} != ground truth shape {gt_mm.shape}")
    # Work in float64 (inputs are often float32) and in blocks of frames, so that a 300k-frame
    # test set does not allocate several (F, J, 3) temporaries at once.
    out = np.empty(gt_mm.shape[:2], dtype=np.float64)
    block = 65536
    for start in range(0, gt_mm.shape[0], block):
        diff = pred_mm[start : start + block].astype(np.float64) - gt_mm[start : start + block]
        np.sqrt(np.einsum("fjc,fjc->fj", diff, diff), out=out[start : start + block])
    return out


def mean_error(errors: np.ndarray) -> float:
    """Mean joint error in mm over all frames and joints of (F, J) ``errors``."""
    errors = _check_errors(errors)
    return float(errors.mean())


def per_joint_error(errors: np.ndarray) -> np.ndarray:
    """(J,) mean error of each joint over the frames of (F, J) ``errors``, in mm."""
    errors = _check_errors(errors)
    return errors.mean(axis=0)


def item_errors(errors: np.ndarray, mode: str) -> np.ndarray:
    """The errors a success curve counts, for one mode.

    Args:
        errors: (F, J) per-joint errors in mm.
        mode: one of :data:`MODES`.

    Returns:
        ``max-frame``: (F,) worst joint of each frame; ``mean-frame``: (F,) mean joint error of
        each frame; ``joint``: (F * J,) all errors, frame-major.
    """
    errors = _check_errors(errors)
    if mode == "max-frame":
        return errors.max(axis=1)
    if mode == "mean-frame":
        return errors.mean(axis=1)
    if mode == "joint":
        return errors.reshape(-1)
    raise ValueError(f"unknown success-curve mode {mode!r}; expected one of {', '.join(MODES)}")


def fraction_within(values: np.ndarray, thresholds: Sequence[float] | np.ndarray) -> np.ndarray:
    """Fraction of ``values`` that are ``<= t`` for each threshold ``t``.

    Args:
        values: (N,) non-negative errors in mm (N >= 1).
        thresholds: (T,) thresholds in mm, any order.

    Returns:
        (T,) float64 fractions in [0, 1].
    """
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    thresholds = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    if values.size == 0:
        raise ValueError("no errors to score")
    if np.all(thresholds == np.round(thresholds)) and thresholds.min(initial=0) >= 0:
        # Integer thresholds (the 0..84 mm curve): err <= t  <=>  ceil(err) <= t for integer t,
        # so one bincount replaces a sort of all F x J errors.
        top = int(thresholds.max(initial=0)) + 1
        histogram = np.zeros(top + 1, dtype=np.int64)
        for start in range(0, values.size, 1 << 20):  # blocks keep the temporaries in cache
            bins = np.minimum(np.ceil(values[start : start + (1 << 20)]), top).astype(np.int64)
            histogram += np.bincount(bins, minlength=top + 1)
        counts = np.cumsum(histogram)[thresholds.astype(np.int64)]
    else:
        counts = np.searchsorted(np.sort(values), thresholds, side="right")
    return counts / values.size


def success_curve(
    errors: np.ndarray, mode: str, thresholds: Sequence[float] | np.ndarray = THRESHOLDS_MM
) -> np.ndarray:
    """Success rate per threshold for one mode (see the module docstring).

    Args:
        errors: (F, J) per-joint errors in mm.
        mode: one of :data:`MODES`.
        thresholds: (T,) thresholds in mm; default 0..84 mm.

    Returns:
        (T,) fractions in [0, 1].
    """
    return fraction_within(item_errors(errors, mode), thresholds)


def summarize(errors: np.ndarray, thresholds: Sequence[float] | np.ndarray = THRESHOLDS_MM) -> dict:
    """The standard summary of (F, J) ``errors`` as plain Python types (JSON-ready).

    Returns:
        ``{"frames": F, "joints": J, "mean_error_mm": float, "per_joint_error_mm": [J floats],
        "fraction_within": {mode: [T floats] for mode in MODES}}``.
    """
    errors = _check_errors(errors)
    return {
        "frames": int(errors.shape[0]),
        "joints": int(errors.shape[1]),
        "mean_error_mm": mean_error(errors),
        "per_joint_error_mm": per_joint_error(errors).tolist(),
        "fraction_within": {m: success_curve(errors, m, thresholds).tolist() for m in MODES},
    }


def group_summaries(
    errors: np.ndarray,
    groups: Sequence[str] | np.ndarray,
    thresholds: Sequence[float] | np.ndarray = THRESHOLDS_MM,
) -> dict[str, dict]:
    """:func:`summarize` per group of frames (subjects, seen/unseen ...).

    Args:
        errors: (F, J) per-joint errors in mm.
        groups: (F,) group label of each frame (converted to str).
        thresholds: as in :func:`summarize`.

    Returns:
        ``{label: summary}`` in sorted label order (numeric labels sort numerically).
    """
    errors = _check_errors(errors)
    groups = as_str_array(groups)
    if groups.shape != (errors.shape[0],):
        raise ValueError(f"groups must be ({errors.shape[0]},), got {groups.shape}")
    labels = sorted(set(groups.tolist()), key=_natural_key)
    return {g: summarize(errors[groups == g], thresholds) for g in labels}


def seen_unseen(subjects: Sequence[str] | np.ndarray, seen_subjects) -> np.ndarray:
    """Label each frame ``"seen"`` or ``"unseen"`` (HANDS2017's split of the test subjects).

    Args:
        subjects: (F,) subject of each frame.
        seen_subjects: the subjects that also appear in the training set.

    Returns:
        (F,) str array of ``"seen"`` / ``"unseen"``.
    """
    subjects = as_str_array(subjects)
    seen = np.isin(subjects, np.asarray(sorted({str(s) for s in seen_subjects}), dtype=str))
    return np.where(seen, "seen", "unseen")


#: Viewpoint bins of the community evaluation (xinghaochen/awesome-hand-pose-estimation
#: ``evaluation/src/compute_error.py``): yaw -40..40 and pitch -10..90 degrees, every 2 degrees.
YAW_BINS_DEG = np.arange(-40, 41, 2)
PITCH_BINS_DEG = np.arange(-10, 91, 2)
ANGLE_BIN_DEG = 2


def error_by_angle(errors: np.ndarray, angles_deg: np.ndarray, bins_deg: np.ndarray) -> dict:
    """Mean error of the frames whose viewpoint angle rounds to each bin (the community's rule:
    ``round(angle / 2) * 2 == bin``).

    Args:
        errors: (F, J) per-joint errors in mm.
        angles_deg: (F,) one viewpoint angle per frame (yaw or pitch), degrees.
        bins_deg: the bin centres, degrees (:data:`YAW_BINS_DEG`, :data:`PITCH_BINS_DEG`).

    Returns:
        ``{"bins_deg": [...], "mean_error_mm": [... or None], "frames": [...]}``: each bin's
        mean over its frames of the frame's mean joint error (None for an empty bin).

    Example:
        >>> error_by_angle(np.array([[1.0], [3.0], [5.0]]), np.array([0.4, 1.2, 3.1]),
        ...                np.array([0, 2, 4]))["mean_error_mm"]
        [1.0, 4.0, None]
    """
    errors = _check_errors(errors)
    angles = np.asarray(angles_deg, dtype=np.float64).reshape(-1)
    if len(angles) != len(errors):
        raise ValueError(f"{len(angles)} angles for {len(errors)} frames")
    per_frame = errors.mean(axis=1)
    binned = np.round(angles / ANGLE_BIN_DEG) * ANGLE_BIN_DEG
    means, counts = [], []
    for b in np.asarray(bins_deg, dtype=np.float64):
        sel = binned == b
        counts.append(int(sel.sum()))
        means.append(float(per_frame[sel].mean()) if sel.any() else None)
    return {"bins_deg": [float(b) for b in bins_deg], "mean_error_mm": means, "frames": counts}


def naive_success_curve(errors: np.ndarray, mode: str, thresholds=THRESHOLDS_MM) -> np.ndarray:
    """Readable reference for :func:`success_curve` (a loop over thresholds, as the community
    script writes it); used by the tests to check the fast version."""
    values = item_errors(errors, mode)
    return np.array([np.count_nonzero(values <= t) / values.size for t in thresholds])


def as_str_array(labels) -> np.ndarray:
    """(N,) fixed-width str array of ``labels`` (any sequence, including NumPy's variable-width
    StringDType arrays that zarr returns, which ``astype(str)`` refuses)."""
    return np.array([str(x) for x in np.asarray(labels).reshape(-1).tolist()], dtype=str)


def _check_errors(errors: np.ndarray) -> np.ndarray:
    errors = np.asarray(errors, dtype=np.float64)
    if errors.ndim != 2 or errors.shape[0] == 0 or errors.shape[1] == 0:
        raise ValueError(f"errors must be (F, J) with F, J >= 1, got {errors.shape}")
    return errors


def _natural_key(label: str):
    return (0, int(label), "") if label.isdigit() else (1, 0, label)
