"""HANDS2017 reader: annotation lines, boxes, optional test ground truth and subjects, errors."""

from __future__ import annotations

import numpy as np
import pytest

from handbench.datasets import get_corpus, hands2017
from handbench.datasets._text import is_skipped
from handbench.errors import HandbenchError, InputFormatError

try:
    from test_datasets_fakes import write_fake_hands2017
except ImportError:  # tests/ imported as a package
    from tests.test_datasets_fakes import write_fake_hands2017

# A training line as the release writes it: name, 63 tab-separated numbers, a trailing tab.
REAL_LOOKING = (
    "image_D00000001.png\t-27.5716\t-42.3089\t386.595\t-50.9861\t-55.3545\t375.7656\t"
    + "\t".join(f"{v:.3f}" for v in np.arange(57) * 1.5 - 40.0)
    + "\t"
)


def test_spec_holds_the_facts():
    spec = get_corpus("hands2017")
    assert spec.layout.name == "bighand21" and spec.depth_range_mm == (100.0, 1500.0)
    assert spec.camera.fx == pytest.approx(475.065948) and not spec.camera.native_y_up


def test_one_real_looking_line_parses_to_its_numbers(tmp_path):
    write_fake_hands2017(tmp_path, train=1, test=1)
    (tmp_path / "training/Training_Annotation.txt").write_text(REAL_LOOKING + "\n")
    (rec,) = hands2017.read(tmp_path, "train")
    assert rec.frame_id == "training/images/image_D00000001.png"
    assert rec.joints_mm.shape == (21, 3)
    assert rec.joints_mm[0].tolist() == [-27.5716, -42.3089, 386.595]
    assert rec.joints_mm[1].tolist() == [-50.9861, -55.3545, 375.7656]
    assert rec.joints_mm[20, 2] == pytest.approx(56 * 1.5 - 40.0)
    assert rec.source.endswith("Training_Annotation.txt:1") and rec.subject == ""


def test_train_and_test_records(tmp_path):
    truth = write_fake_hands2017(tmp_path, train=3, test=4)
    train = list(hands2017.read(tmp_path, "train"))
    assert [r.frame_id for r in train] == [f"training/images/image_D{i:08d}.png" for i in (1, 2, 3)]
    for r in train:
        np.testing.assert_allclose(r.joints_mm, truth[r.frame_id], atol=5e-5)
        assert r.bbox_px is None
    test = list(hands2017.read(tmp_path, "test"))
    assert [r.frame_id for r in test] == [f"frame/images/image_D{i:08d}.png" for i in (1, 2, 3, 4)]
    assert [r.subject for r in test] == ["1", "2", "1", "2"]  # from frame/Test_Subjects.txt
    box = (tmp_path / "frame/BoundingBox.txt").read_text().splitlines()[1].split()[1:]
    assert test[1].bbox_px == tuple(float(b) for b in box)
    for r in test:
        np.testing.assert_allclose(r.joints_mm, truth[r.frame_id], atol=5e-5)


def test_test_without_annotation_or_subjects(tmp_path):
    write_fake_hands2017(tmp_path, train=1, test=3, test_annotation=False, subjects=False)
    test = list(hands2017.read(tmp_path, "test"))
    assert all(r.joints_mm is None and r.subject == "" for r in test)
    assert all(r.bbox_px is not None for r in test)


def test_test_annotation_from_another_path(tmp_path):
    truth = write_fake_hands2017(tmp_path, train=1, test=2)
    moved = tmp_path / "released_gt.txt"
    (tmp_path / hands2017.TEST_ANNOTATION_FILE).rename(moved)
    assert all(r.joints_mm is None for r in hands2017.read(tmp_path, "test"))
    recs = list(hands2017.read(tmp_path, "test", test_annotation=moved))
    np.testing.assert_allclose(recs[1].joints_mm, truth[recs[1].frame_id], atol=5e-5)
    with pytest.raises(HandbenchError, match="test annotation file not found"):
        list(hands2017.read(tmp_path, "test", test_annotation=tmp_path / "nope.txt"))


def test_malformed_line_names_file_and_line_and_skip_mode_records_it(tmp_path):
    write_fake_hands2017(tmp_path, train=4, test=1)
    ann = tmp_path / "training/Training_Annotation.txt"
    lines = ann.read_text().splitlines()
    lines[2] = lines[2].rstrip().rsplit("\t", 1)[0]  # line 3 loses its last number
    ann.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputFormatError) as info:
        list(hands2017.read(tmp_path, "train"))
    msg = str(info.value)
    assert f"{ann}:3: expected 63 numbers after the name, found 62" in msg and "\n" not in msg
    recs = list(hands2017.read(tmp_path, "train", on_error="skip"))
    assert [r.frame_id for r in recs][2] == "training/images/image_D00000003.png"
    assert [is_skipped(r) for r in recs] == [False, False, True, False]
    assert recs[2].error.startswith(f"{ann}:3: expected 63 numbers")


def test_non_numbers_and_duplicates_are_named(tmp_path):
    write_fake_hands2017(tmp_path, train=2, test=1)
    ann = tmp_path / "training/Training_Annotation.txt"
    lines = ann.read_text().splitlines()
    ann.write_text(lines[0].replace("\t", "\tabc\t", 1).replace("\tabc", "", 0) + "\n")
    first = lines[0].split("\t")
    first[5] = "12,5"
    ann.write_text("\t".join(first) + "\n" + lines[1] + "\n")
    with pytest.raises(InputFormatError, match=r":1: '12,5' is not a number"):
        list(hands2017.read(tmp_path, "train"))
    ann.write_text(lines[0] + "\n" + lines[1] + "\n" + lines[0] + "\n")
    with pytest.raises(InputFormatError, match=r":3: image_D00000001.png is annotated twice"):
        list(hands2017.read(tmp_path, "train"))


def test_box_must_have_a_size(tmp_path):
    write_fake_hands2017(tmp_path, train=1, test=2)
    bbox = tmp_path / "frame/BoundingBox.txt"
    bbox.write_text("image_D00000001.png 10 20 0 40\nimage_D00000002.png 1 2 3 4\n")
    with pytest.raises(InputFormatError, match=r"BoundingBox.txt:1: box width and height"):
        list(hands2017.read(tmp_path, "test"))


def test_listing_and_images_must_agree(tmp_path):
    write_fake_hands2017(tmp_path, train=3, test=1)
    (tmp_path / "training/images/image_D00000002.png").unlink()
    with pytest.raises(HandbenchError, match=r"lists 1 frames without a depth image.*D00000002"):
        list(hands2017.read(tmp_path, "train"))
    recs = list(hands2017.read(tmp_path, "train", on_error="skip"))
    assert [is_skipped(r) for r in recs] == [False, True, False]


def test_test_annotation_must_cover_the_frames(tmp_path):
    write_fake_hands2017(tmp_path, train=1, test=3)
    gt = tmp_path / hands2017.TEST_ANNOTATION_FILE
    gt.write_text("\n".join(gt.read_text().splitlines()[:2]) + "\n")
    with pytest.raises(HandbenchError, match=r"has no line for 1 frames \(image_D00000003.png\)"):
        list(hands2017.read(tmp_path, "test"))
    recs = list(hands2017.read(tmp_path, "test", on_error="skip"))
    assert [is_skipped(r) for r in recs] == [False, False, True]


def test_missing_tree(tmp_path):
    with pytest.raises(HandbenchError) as info:
        list(hands2017.read(tmp_path, "test"))
    msg = str(info.value)
    assert msg.startswith(f"HANDS2017 raw tree not found at {tmp_path}: missing ")
    assert "frame/BoundingBox.txt" in msg and "frame/images/image_D*.png" in msg
    assert hands2017.HOMEPAGE in msg


def test_load_depth_rejects_an_8_bit_image(tmp_path):
    import cv2

    path = tmp_path / "image_D00000001.png"
    cv2.imwrite(str(path), np.zeros((480, 640), np.uint8))
    with pytest.raises(InputFormatError, match="expected a 16-bit 1-channel PNG, found 8-bit"):
        hands2017.load_depth(path)


def test_subject_file_must_match_the_split(tmp_path):
    write_fake_hands2017(tmp_path, train=1, test=2)
    subj = tmp_path / "frame/Test_Subjects.txt"
    subj.write_text("image_D00000001.png\t3\nimage_D00000009.png\t4\n")
    with pytest.raises(InputFormatError, match=r"Test_Subjects.txt:2: image_D00000009.png is not"):
        list(hands2017.read(tmp_path, "test"))
    subj.write_text("image_D00000001.png\t3\n")
    with pytest.raises(InputFormatError, match=r"no subject for 1 frames \(image_D00000002.png\)"):
        list(hands2017.read(tmp_path, "test"))
    other = tmp_path / "subjects.txt"
    other.write_text("image_D00000001.png 7\nimage_D00000002.png 8\n")
    assert [r.subject for r in hands2017.read(tmp_path, "test", subjects_file=other)] == ["7", "8"]


@pytest.mark.parametrize("train_dir, test_dir", [("Training", "Frame"), ("Training", "frame")])
def test_either_case_of_the_split_folders_reads(tmp_path, train_dir, test_dir):
    """``Training/`` (the organisers' code) as well as ``training/``; frame ids stay lower-case."""
    from handbench.synth import write_raw

    root = write_raw("hands2017", tmp_path / "raw", frames=3, test_frames=2, train_subjects=1,
                     unseen_subjects=1)  # fmt: skip
    before = {s: list(hands2017.read(root, s)) for s in ("train", "test")}
    (root / "training").rename(root / train_dir)
    (root / "frame").rename(root / test_dir)
    for split, folder in (("train", train_dir), ("test", test_dir)):
        after = list(hands2017.read(root, split))
        assert [r.frame_id for r in after] == [r.frame_id for r in before[split]]
        assert after[0].frame_id.startswith(hands2017.SPLIT_DIRS[split] + "/images/")
        for a, b in zip(after, before[split], strict=True):
            assert a.depth_path == root / folder / "images" / a.frame_id.rsplit("/", 1)[1]
            assert a.depth_path.is_file() and a.bbox_px == b.bbox_px and a.subject == b.subject
            np.testing.assert_array_equal(a.joints_mm, b.joints_mm)
    (root / "training").symlink_to(root / train_dir)  # a link to the other spelling: the same
    assert len(list(hands2017.read(root, "train"))) == len(before["train"])
    (root / "training").unlink()
    (root / "training").mkdir()  # both spellings side by side: which one is meant?
    with pytest.raises(HandbenchError, match=r"holds both training/ and Training/: keep one"):
        list(hands2017.read(root, "train"))
