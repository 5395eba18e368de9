"""BigHand2.2M reader on the released layout (bare indices, suffixed annotation names, README
files, annotated frames without an image), the older layouts, the subject split and errors.

The trees come from handbench's synthetic writer; the expected joints are parsed here from the
annotation files with a plain split on tabs (as the public loaders do), not with handbench's
parser.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from handbench.datasets import bighand, get_corpus
from handbench.datasets._text import is_skipped, natural_key, split_name
from handbench.errors import HandbenchError, InputFormatError
from handbench.synth import write_raw

NOTE = "_loc_shift_made_by_qi_20180112_v2.txt"


def write_tree(root, frames=30, subjects=3, **options):
    return write_raw("bighand", root, frames=frames, subjects=subjects, **options)


def annotation_truth(root) -> dict:
    """frame id -> (21, 3) from the annotation files, split on tabs like the public loaders."""
    truth = {}
    for subj in sorted(os.listdir(root / "full_annotation")):
        for name in os.listdir(root / "full_annotation" / subj):
            if name.startswith("README"):
                continue
            folder = name.split("_")[0]
            for line in (root / "full_annotation" / subj / name).read_text().splitlines():
                first, *values = line.split("\t")
                if "/" not in first:
                    first = f"{subj}/{folder}/image_D{first}.png"
                truth[first] = np.array([float(v) for v in values if v], float).reshape(21, 3)
    return truth


def amend(root) -> None:
    """What the public loader's amend_annotations.py does: the full relative path first."""
    for path in (root / "full_annotation").glob("*/*.txt"):
        if path.name.startswith("README"):
            continue
        folder = f"{path.parent.name}/{path.name.split('_')[0]}"
        lines = [ln.split("\t", 1) for ln in path.read_text().splitlines()]
        path.write_text("".join(f"{folder}/image_D{i}.png\t{rest}\n" for i, rest in lines))


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return write_tree(tmp_path_factory.mktemp("bighand") / "raw")


def test_spec():
    spec = get_corpus("bighand")
    assert spec.splits == ("train", "test", "all") and spec.layout.name == "bighand21"
    assert spec.depth_range_mm == bighand.DEPTH_RANGE_MM and "Yuan" in spec.citation


def test_a_line_whose_name_holds_a_space():
    line = "Subject_1/1 75/image_D00000001.png\t-27.5716\t-42.3089\t386.595\t"
    name, rest = split_name(line)
    assert name == "Subject_1/1 75/image_D00000001.png"
    assert [float(t) for t in rest.split()] == [-27.5716, -42.3089, 386.595]


def test_the_writer_writes_the_released_layout(tree):
    ann = tree / "full_annotation/Subject_1"
    names = sorted(os.listdir(ann), key=natural_key)
    assert names[0] == "1 75" + NOTE and "README.txt" in names
    assert all(n == "README.txt" or n.endswith(NOTE) for n in names)
    first = (ann / names[0]).read_text().splitlines()[0]
    assert first.startswith("00000001\t") and first.endswith("\t")
    assert len(first.split("\t")) == 1 + 63 + 1  # index, 63 numbers, the empty last field
    marker = json.loads((tree / "handbench_synth.json").read_text())
    lacking = marker["annotated_without_image"]
    assert len(lacking) == 2 and not any((tree / fid).exists() for fid in lacking)


def test_released_tree_reads_every_annotated_frame(tree):
    truth = annotation_truth(tree)
    records = list(bighand.read(tree, "all"))
    assert [r.frame_id for r in records] == sorted(truth, key=natural_key)
    lacking = set(json.loads((tree / "handbench_synth.json").read_text())[
        "annotated_without_image"])  # fmt: skip
    for r in records:
        if r.frame_id in lacking:
            assert is_skipped(r) and bighand.NO_IMAGE in r.error and r.joints_mm is None
            assert r.error.startswith(str(tree / "full_annotation" / r.frame_id.split("/")[0]))
        else:
            assert not is_skipped(r) and r.depth_path == tree / r.frame_id
            np.testing.assert_array_equal(r.joints_mm, truth[r.frame_id])
    assert sum(is_skipped(r) for r in records) == len(lacking)


def test_amended_copies_and_the_old_layout_read_the_same(tree, tmp_path):
    expected = [(r.frame_id, bighand.NO_IMAGE in r.error, r.joints_mm)
                for r in bighand.read(tree, "all")]  # fmt: skip
    copy = tmp_path / "copy"
    shutil.copytree(tree, copy)
    amend(copy)
    line = next((copy / "full_annotation/Subject_1").glob("1 75_*")).read_text().split("\t")[0]
    assert line == "Subject_1/1 75/image_D00000001.png"
    for variant in ("amended", "old"):
        if variant == "old":  # the guessed layout of handbench 0.1: <folder>.txt
            for path in (copy / "full_annotation").glob("*/*" + NOTE):
                path.rename(path.with_name(path.name.split("_")[0] + ".txt"))
        got = [(r.frame_id, bighand.NO_IMAGE in r.error, r.joints_mm)
               for r in bighand.read(copy, "all")]  # fmt: skip
        assert [g[:2] for g in got] == [e[:2] for e in expected], variant
        for (_, _, a), (_, _, b) in zip(got, expected, strict=True):
            assert (a is None and b is None) or np.array_equal(a, b)


def test_read_a_hand_written_released_file(tmp_path):
    root = write_tree(tmp_path / "raw", frames=2, subjects=1, view_ranges=1, missing_images=0)
    numbers = [f"{v:.4f}" for v in np.linspace(-100.0, 500.0, 63)]
    ann = root / "full_annotation/Subject_1" / ("1 75" + NOTE)
    ann.write_text(
        "00000001\t" + "\t".join(numbers) + "\t\n"
        "\n"  # a blank line is ignored
        "Subject_1/1 75/image_D00000002.png " + " ".join(numbers[::-1]) + "\n"
        "00000003\t" + "\t".join(numbers) + "\t\n"  # annotated, no image
    )
    first, second, third = bighand.read(root, "all")
    assert (first.frame_id, first.subject) == ("Subject_1/1 75/image_D00000001.png", "1")
    written = np.array([float(t) for t in numbers])
    np.testing.assert_array_equal(first.joints_mm, written.reshape(21, 3))
    np.testing.assert_array_equal(second.joints_mm.ravel(), written[::-1])
    assert first.joints_mm[0].tolist() == [-100.0, -90.3226, -80.6452]
    assert (first.source, second.source) == (f"{ann}:1", f"{ann}:3")
    assert third.frame_id == "Subject_1/1 75/image_D00000003.png"
    assert third.error == f"{ann}:4: {bighand.NO_IMAGE} ({root / third.frame_id})"


def test_the_folder_an_annotation_file_names():
    folders = ["1 75", "301 375", "ego", "ego_2"]
    assert bighand.annotation_folder("301 375_loc_shift_made_by_qi_20180112_v2", folders) == (
        "301 375"
    )
    assert bighand.annotation_folder("301 375", folders) == "301 375"
    assert bighand.annotation_folder("ego_2_v1", folders) == "ego_2"  # the longest folder
    assert bighand.annotation_folder("76 150_v1", folders) == "76 150"  # no folder: up to "_"


def test_readme_files_are_not_annotations(tmp_path):
    root = write_tree(tmp_path / "raw", frames=2, subjects=1, view_ranges=1, missing_images=0)
    for name in ("README.txt", "README_v2.txt", "readme.txt"):
        (root / "full_annotation/Subject_1" / name).write_text("1 75: first viewpoints\n")
    assert len(list(bighand.read(root, "all"))) == 2


def test_two_annotation_files_of_one_folder_are_refused(tmp_path):
    root = write_tree(tmp_path / "raw", frames=2, subjects=1, view_ranges=1, missing_images=0)
    ann = root / "full_annotation/Subject_1"
    shutil.copy(ann / ("1 75" + NOTE), ann / "1 75_v1.txt")
    both = r"1 75_loc_shift\S* and 1 75_v1\.txt in .* both annotate"
    with pytest.raises(HandbenchError, match=both):
        list(bighand.read(root, "all"))


def test_natural_order_of_folders():
    folders = ["ego", "76 150", "1 75", "151 225", "226 300"]
    assert sorted(folders, key=natural_key) == ["1 75", "76 150", "151 225", "226 300", "ego"]
    assert sorted(["Subject_10", "Subject_2"], key=natural_key) == ["Subject_2", "Subject_10"]


def test_split_by_subject(tmp_path):
    root = write_tree(tmp_path / "raw", frames=20, subjects=10, missing_images=0)
    train = list(bighand.read(root, "train"))
    test = list(bighand.read(root, "test"))
    assert {r.subject for r in train} == {str(s) for s in range(1, 9)}
    assert {r.subject for r in test} == {"9", "10"}
    assert [r.subject for r in test] == ["9", "9", "10", "10"]  # subject 10 after 9
    assert len(train) + len(test) == len(list(bighand.read(root, "all"))) == 20
    chosen = list(bighand.read(root, "test", test_subjects="Subject_2,9"))
    assert {r.subject for r in chosen} == {"2", "9"}


def test_empty_split_says_which_subjects_exist(tree):
    with pytest.raises(HandbenchError, match=r"split 'test' is empty.*holds subjects 1, 2, 3"):
        list(bighand.read(tree, "test", test_subjects=(5,)))


def test_a_line_of_another_folder_is_named(tmp_path):
    root = write_tree(tmp_path / "raw", frames=2, subjects=1, view_ranges=1, missing_images=0)
    amend(root)
    ann = root / "full_annotation/Subject_1" / ("1 75" + NOTE)
    ann.write_text(ann.read_text().replace("Subject_1/1 75/image_D00000002", "Subject_1/ego/x"))
    with pytest.raises(
        InputFormatError, match=r"1 75_loc\S*\.txt:2: Subject_1/ego/x.png is not in folder"
    ):
        list(bighand.read(root, "all"))


def test_malformed_line_and_skip_mode(tmp_path):
    root = write_tree(tmp_path / "raw", frames=3, subjects=1, view_ranges=1, missing_images=0)
    ann = root / "full_annotation/Subject_1" / ("1 75" + NOTE)
    lines = ann.read_text().splitlines()
    lines[1] = lines[1].replace("\t", "\tnan\t", 1).rsplit("\t", 2)[0]  # still 63 tokens
    ann.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputFormatError, match=r"v2\.txt:2: non-finite value"):
        list(bighand.read(root, "all"))
    recs = list(bighand.read(root, "all", on_error="skip"))
    assert [r.frame_id.rsplit("/", 1)[1] for r in recs] == [
        f"image_D0000000{i}.png" for i in (1, 2, 3)
    ]
    assert [is_skipped(r) for r in recs] == [False, True, False]
    assert recs[1].error.startswith(f"{ann}:2: non-finite")


def test_an_image_the_annotation_does_not_list(tmp_path):
    root = write_tree(tmp_path / "raw", frames=2, subjects=1, view_ranges=1, missing_images=0)
    folder = root / "Subject_1/1 75"
    shutil.copy(folder / "image_D00000002.png", folder / "image_D00000007.png")
    with pytest.raises(HandbenchError, match=r"1 75 holds 1 depth images that .* does not list"):
        list(bighand.read(root, "all"))
    recs = list(bighand.read(root, "all", on_error="skip"))
    assert recs[-1].frame_id.endswith("image_D00000007.png") and "not listed" in recs[-1].error


def test_image_folder_without_annotation(tmp_path):
    root = write_tree(tmp_path / "raw", frames=2, subjects=1, view_ranges=2, missing_images=0)
    (root / "full_annotation/Subject_1" / ("76 150" + NOTE)).unlink()
    with pytest.raises(
        HandbenchError, match=r"1 image folders .* no annotation file.*Subject_1/76 150"
    ):
        list(bighand.read(root, "all"))
    recs = list(bighand.read(root, "all", on_error="skip"))
    assert [(r.frame_id, is_skipped(r)) for r in recs] == [
        ("Subject_1/1 75/image_D00000001.png", False),
        ("Subject_1/76 150/image_D00000001.png", True),
    ]


def test_missing_tree(tmp_path):
    with pytest.raises(HandbenchError) as info:
        list(bighand.read(tmp_path, "train"))
    msg = str(info.value)
    assert msg.startswith(f"BigHand2.2M raw tree not found at {tmp_path}")
    assert "full_annotation/Subject_<n>/<a> <b>_<note>.txt" in msg and "Subject_<n>/<a> <b>/" in msg
    assert bighand.HOMEPAGE in msg
