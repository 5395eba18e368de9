"""FHAD reader: skeleton rows, the cross-subject split, the skip list, row/image counts."""

from __future__ import annotations

import numpy as np
import pytest

from handbench.datasets import fhad, get_corpus
from handbench.datasets._text import is_skipped
from handbench.errors import HandbenchError, InputFormatError

try:
    from test_datasets_fakes import write_fake_fhad
except ImportError:  # tests/ imported as a package
    from tests.test_datasets_fakes import write_fake_fhad


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("fhad")
    return root, write_fake_fhad(root)


def test_spec():
    spec = get_corpus("fhad")
    assert spec.layout.name == "bighand21" and spec.camera == get_corpus("bighand").camera
    assert fhad.TRAIN_SUBJECTS == ("1", "3", "4")
    assert "Subject_2/close_milk/4" in fhad.SKIP_SEQUENCES


def test_a_skeleton_line_drops_the_frame_number(tmp_path):
    write_fake_fhad(tmp_path, {"Subject_1/pour_milk/1": 1})
    values = np.arange(63) * 2.5 - 60.0
    line = "0 " + " ".join(f"{v:g}" for v in values)  # t x1 y1 z1 ... x21 y21 z21
    (tmp_path / "Hand_pose_annotation_v1/Subject_1/pour_milk/1/skeleton.txt").write_text(line)
    (rec,) = fhad.read(tmp_path, "train")
    assert rec.frame_id == "Video_files/Subject_1/pour_milk/1/depth/depth_0000.png"
    np.testing.assert_array_equal(rec.joints_mm, values.reshape(21, 3))
    assert rec.subject == "1" and rec.source.endswith("skeleton.txt:1")


def test_cross_subject_split_and_skip_list(tree):
    root, truth = tree
    train = list(fhad.read(root, "train"))
    assert [r.frame_id for r in train] == [
        "Video_files/Subject_1/open_juice_bottle/1/depth/depth_0000.png",
        "Video_files/Subject_1/open_juice_bottle/1/depth/depth_0001.png",
        "Video_files/Subject_3/open_juice_bottle/2/depth/depth_0000.png",
    ]
    test = list(fhad.read(root, "test"))
    assert [r.frame_id.split("/depth/")[0] for r in test] == (
        ["Video_files/Subject_2/pour_milk/1"] * 3
        + ["Video_files/Subject_5/charge_cell_phone/1"] * 2
    )
    assert [r.subject for r in test] == ["2", "2", "2", "5", "5"]
    assert not any("close_milk/4" in r.frame_id for r in train + test)  # the protocol's skip list
    for r in train + test:
        np.testing.assert_allclose(r.joints_mm, truth[r.frame_id], atol=5e-5)
    kept = list(fhad.read(root, "test", skip_sequences=()))
    assert sum("close_milk/4" in r.frame_id for r in kept) == 2
    assert len(list(fhad.read(root, "all"))) == len(truth) - 2


def test_rows_and_depth_images_must_agree(tmp_path):
    write_fake_fhad(tmp_path, {"Subject_1/pour_milk/1": 3})
    (tmp_path / "Video_files/Subject_1/pour_milk/1/depth/depth_0002.png").unlink()
    with pytest.raises(HandbenchError, match=r"has 3 rows but .* holds 2 depth images"):
        list(fhad.read(tmp_path, "train"))
    recs = list(fhad.read(tmp_path, "train", on_error="skip"))
    assert [is_skipped(r) for r in recs] == [False, False, True]


def test_malformed_row_is_named_and_keeps_its_place_in_skip_mode(tmp_path):
    write_fake_fhad(tmp_path, {"Subject_1/pour_milk/1": 3})
    skel = tmp_path / "Hand_pose_annotation_v1/Subject_1/pour_milk/1/skeleton.txt"
    lines = skel.read_text().splitlines()
    lines[1] = lines[1].rsplit(" ", 1)[0]  # 63 columns instead of 64
    skel.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputFormatError, match=r"skeleton\.txt:2: expected 64 numbers"):
        list(fhad.read(tmp_path, "train"))
    recs = list(fhad.read(tmp_path, "train", on_error="skip"))
    assert [r.frame_id[-14:] for r in recs] == [
        "depth_0000.png",
        "depth_0001.png",
        "depth_0002.png",
    ]
    assert [is_skipped(r) for r in recs] == [False, True, False]


def test_missing_tree(tmp_path):
    with pytest.raises(HandbenchError) as info:
        list(fhad.read(tmp_path, "train"))
    msg = str(info.value)
    assert msg.startswith("FHAD raw tree not found at")
    assert "Hand_pose_annotation_v1_1 or Hand_pose_annotation_v1/Subject_<s>/<action>/<seq>/" in msg
    assert fhad.HOMEPAGE in msg


def test_either_annotation_folder_name_reads(tmp_path):
    """The release README's Hand_pose_annotation_v1_1 and the example code's ..._v1."""
    truth = write_fake_fhad(tmp_path, {"Subject_1/pour_milk/1": 2})
    v1 = [(r.frame_id, r.joints_mm) for r in fhad.read(tmp_path, "train")]
    assert fhad.annotation_dir(tmp_path) == "Hand_pose_annotation_v1"
    (tmp_path / "Hand_pose_annotation_v1").rename(tmp_path / "Hand_pose_annotation_v1_1")
    assert fhad.annotation_dir(tmp_path) == "Hand_pose_annotation_v1_1"
    records = list(fhad.read(tmp_path, "train"))
    assert [(r.frame_id, r.joints_mm.tolist()) for r in records] == [
        (f, j.tolist()) for f, j in v1
    ]
    assert sorted(truth) == [f for f, _ in v1]
    assert "Hand_pose_annotation_v1_1/Subject_1/pour_milk/1/skeleton.txt:1" in records[0].source


def test_both_annotation_folders_warn_and_the_readme_name_is_read(tmp_path, capsys):
    from handbench.cli import main

    write_fake_fhad(tmp_path, {"Subject_1/pour_milk/1": 2})
    old = tmp_path / "Hand_pose_annotation_v1"
    new = tmp_path / "Hand_pose_annotation_v1_1"
    new.mkdir()
    (old / "Subject_1").rename(new / "Subject_1")
    (old / "Subject_9/other/1").mkdir(parents=True)
    (old / "Subject_9/other/1/skeleton.txt").write_text("not read\n")
    with pytest.warns(UserWarning, match=r"both Hand_pose_annotation_v1_1/ and .*_v1/"):
        records = list(fhad.read(tmp_path, "train"))
    assert len(records) == 2 and all("_v1_1/" in r.source for r in records)
    # The command line shows the warning as one line.
    out = tmp_path.parent / f"{tmp_path.name}.zarr"  # outside the raw tree
    with pytest.raises(SystemExit) as exc:
        main(["prepare", "fhad", "--root", str(tmp_path), "--out", str(out), "--split", "train",
              "--points", "32", "-q"])  # fmt: skip
    assert exc.value.code == 0
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == [f"warning: {tmp_path} holds both Hand_pose_annotation_v1_1/ and "
                   "Hand_pose_annotation_v1/; reading Hand_pose_annotation_v1_1/ (move the "
                   "other away to silence this)"]  # fmt: skip


def test_an_empty_skeleton_skips_its_sequence(tmp_path):
    """Some released sequences have no annotated frame ("sequences of size 0")."""
    write_fake_fhad(tmp_path, {"Subject_1/pour_milk/1": 2, "Subject_1/use_flash/6": 3})
    skel = tmp_path / "Hand_pose_annotation_v1/Subject_1/use_flash/6/skeleton.txt"
    skel.write_text("")
    records = list(fhad.read(tmp_path, "train"))  # not an error under on_error="raise"
    assert [is_skipped(r) for r in records] == [False, False, True, True, True]
    assert {r.error for r in records[2:]} == {f"{skel}: {fhad.EMPTY_SKELETON}"}
    assert records[2].frame_id == "Video_files/Subject_1/use_flash/6/depth/depth_0000.png"
    # Without depth images either, the sequence is still accounted for, as one entry.
    for png in (tmp_path / "Video_files/Subject_1/use_flash/6/depth").iterdir():
        png.unlink()
    (last,) = list(fhad.read(tmp_path, "train"))[2:]
    assert last.frame_id == "Video_files/Subject_1/use_flash/6/depth" and is_skipped(last)


def test_skip_sequences_as_a_command_line_string(tree):
    """``-O skip_sequences=Subject_2/close_milk/4`` arrives as one string, not characters."""
    root, _ = tree
    one = [r.frame_id for r in fhad.read(root, "all", skip_sequences="Subject_2/close_milk/4")]
    same = [r.frame_id for r in fhad.read(root, "all", skip_sequences=("Subject_2/close_milk/4",))]
    assert one == same and not any("close_milk/4" in f for f in one)
    assert len(one) == len(list(fhad.read(root, "all", skip_sequences=()))) - 2
