"""Metrics on hand-computed arrays, and the fast success curve against the naive loop."""

import numpy as np
import pytest

from handbench.errors import HandbenchError
from handbench.evaluation import metrics
from handbench.evaluation.report import evaluate_arrays, format_table


def _pair():
    """Two frames, two joints; errors [[5, 0], [30, 1]] mm by construction (3-4-5 triangle)."""
    gt = np.array([[[0.0, 0.0, 500.0], [10.0, 10.0, 500.0]], [[0.0, 0.0, 400.0], [1.0, 2.0, 3.0]]])
    pred = gt.copy()
    pred[0, 0] += [3.0, 4.0, 0.0]
    pred[1, 0] += [0.0, 0.0, -30.0]
    pred[1, 1] += [0.0, -1.0, 0.0]
    return gt, pred


def test_joint_errors_are_euclidean_distances():
    gt, pred = _pair()
    errors = metrics.joint_errors(gt, pred)
    assert errors.dtype == np.float64
    np.testing.assert_allclose(errors, [[5.0, 0.0], [30.0, 1.0]])
    # float32 input is promoted; symmetric in its arguments
    np.testing.assert_allclose(metrics.joint_errors(pred.astype(np.float32), gt), errors)


def test_mean_and_per_joint_error():
    errors = np.array([[5.0, 0.0], [30.0, 1.0]])
    assert metrics.mean_error(errors) == pytest.approx(9.0)
    np.testing.assert_allclose(metrics.per_joint_error(errors), [17.5, 0.5])


def test_item_errors_per_mode():
    errors = np.array([[5.0, 0.0], [30.0, 1.0]])
    np.testing.assert_allclose(metrics.item_errors(errors, "max-frame"), [5.0, 30.0])
    np.testing.assert_allclose(metrics.item_errors(errors, "mean-frame"), [2.5, 15.5])
    np.testing.assert_allclose(metrics.item_errors(errors, "joint"), [5.0, 0.0, 30.0, 1.0])
    with pytest.raises(ValueError, match="unknown success-curve mode"):
        metrics.item_errors(errors, "median")


def test_success_curves_by_hand():
    errors = np.array([[5.0, 0.0], [30.0, 1.0]])
    # err <= t: an error equal to the threshold counts as within.
    assert metrics.success_curve(errors, "max-frame", [0, 4, 5, 29, 30]).tolist() == [
        0.0, 0.0, 0.5, 0.5, 1.0,
    ]  # fmt: skip
    assert metrics.success_curve(errors, "mean-frame", [2, 2.5, 15, 15.5]).tolist() == [
        0.0, 0.5, 0.5, 1.0,
    ]  # fmt: skip
    assert metrics.success_curve(errors, "joint", [0, 1, 5, 29, 30]).tolist() == [
        0.25, 0.5, 0.75, 0.75, 1.0,
    ]  # fmt: skip


def test_default_thresholds_are_0_to_84_mm():
    assert metrics.THRESHOLDS_MM.tolist() == list(range(85))
    curve = metrics.success_curve(np.array([[84.0], [84.5], [0.0]]), "max-frame")
    assert curve.shape == (85,)
    assert curve[0] == pytest.approx(1 / 3)
    assert curve[83] == pytest.approx(1 / 3)
    assert curve[84] == pytest.approx(2 / 3)  # 84.5 is beyond the last threshold


@pytest.mark.parametrize("mode", metrics.MODES)
def test_fast_success_curve_matches_naive_loop(mode):
    rng = np.random.default_rng(0)
    # Many errors exactly on integer thresholds, where <= vs < matters.
    errors = np.concatenate(
        [rng.gamma(2.0, 8.0, size=(300, 14)), rng.integers(0, 90, size=(300, 14)).astype(float)]
    )
    fast = metrics.success_curve(errors, mode)
    naive = metrics.naive_success_curve(errors, mode)
    np.testing.assert_array_equal(fast, naive)
    # non-integer thresholds take the sort + searchsorted path
    thresholds = np.linspace(0.0, 90.0, 37)
    np.testing.assert_array_equal(
        metrics.success_curve(errors, mode, thresholds),
        metrics.naive_success_curve(errors, mode, thresholds),
    )


def test_summarize_is_json_ready():
    summary = metrics.summarize(np.array([[5.0, 0.0], [30.0, 1.0]]))
    assert summary["frames"] == 2 and summary["joints"] == 2
    assert summary["mean_error_mm"] == pytest.approx(9.0)
    assert summary["per_joint_error_mm"] == pytest.approx([17.5, 0.5])
    assert set(summary["fraction_within"]) == set(metrics.MODES)
    assert all(len(v) == 85 for v in summary["fraction_within"].values())
    assert isinstance(summary["fraction_within"]["joint"][0], float)


def test_group_summaries_sort_subjects_naturally():
    errors = np.array([[1.0], [2.0], [10.0], [20.0]])
    groups = metrics.group_summaries(errors, ["10", "2", "2", "10"])
    assert list(groups) == ["2", "10"]
    assert groups["2"]["mean_error_mm"] == pytest.approx(6.0)
    assert groups["10"]["mean_error_mm"] == pytest.approx(10.5)
    assert groups["2"]["frames"] == 2


def test_seen_unseen_and_nyu_subjects():
    from handbench.datasets.nyu import subject_of_test_frame

    labels = metrics.seen_unseen(["s1", "s2", "s3"], {"s1", "s3"})
    assert labels.tolist() == ["seen", "unseen", "seen"]
    # frames 1-2440 are subject 1, 2441-8252 subject 2
    subjects = subject_of_test_frame(np.array([1, 2440, 2441, 8252]))
    assert subjects.tolist() == ["1", "1", "2", "2"]


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(F, J, 3\)"):
        metrics.joint_errors(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="prediction shape"):
        metrics.joint_errors(np.zeros((2, 3, 3)), np.zeros((2, 4, 3)))
    with pytest.raises(ValueError):
        metrics.mean_error(np.zeros((0, 3)))


def test_evaluate_arrays_with_subjects_subset_and_seen():
    gt, pred = _pair()
    result = evaluate_arrays(gt, pred, subjects=["a", "b"], seen_subjects=["a"],
                             joint_names=["j0", "j1"])  # fmt: skip
    assert result["frames"] == 2 and result["joints"] == 2
    assert result["mean_error_mm"] == pytest.approx(9.0)
    assert result["per_joint_error_mm"] == pytest.approx([17.5, 0.5])
    assert result["thresholds_mm"] == list(map(float, range(85)))
    assert result["fraction_within"]["max-frame"][5] == 0.5
    assert result["per_subject"]["a"]["mean_error_mm"] == pytest.approx(2.5)
    assert result["per_subject"]["b"]["mean_error_mm"] == pytest.approx(15.5)
    assert result["seen_unseen"]["seen"]["frames"] == 1
    assert result["seen_unseen"]["unseen"]["mean_error_mm"] == pytest.approx(15.5)
    only = evaluate_arrays(gt, pred, joint_subset=[1], joint_names=["j0", "j1"])
    assert only["joints"] == 1 and only["joint_names"] == ["j1"]
    assert only["mean_error_mm"] == pytest.approx(0.5)
    table = format_table([{**result, "label": "toy"}])
    assert "toy" in table and "subject a (mm)" in table and "unseen (mm)" in table


def test_evaluate_arrays_rejects_bad_input():
    gt, pred = _pair()
    with pytest.raises(HandbenchError, match="shape"):
        evaluate_arrays(gt, pred[:, :1])
    with pytest.raises(HandbenchError, match="subjects for"):
        evaluate_arrays(gt, pred, subjects=["a"])
    with pytest.raises(HandbenchError, match="joint subset"):
        evaluate_arrays(gt, pred, joint_subset=[2])
    with pytest.raises(HandbenchError, match="subject of each frame"):
        evaluate_arrays(gt, pred, seen_subjects=["a"])
