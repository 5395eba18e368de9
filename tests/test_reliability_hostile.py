"""What a hostile tester found (issue 20), one test per case, through the real command line.

Each test builds the hostile input by hand and asserts the exact outcome: the one-line error
(and its length), the files left as they were, or the result that is right.
"""

from __future__ import annotations

import zipfile

import pytest

from handbench.cli import main
from handbench.submission import hands2017 as h

FRAMES = 6


def cli(capsys, *args) -> tuple[int, str, str]:
    """Run ``handbench ARGS``; (exit status, stdout, stderr)."""
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return exc.value.code, out, err


def one_error_line(err: str, limit: int = 600) -> str:
    """The single ``error: ...`` line of ``err``, checked to be short."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err[:2000]
    assert len(lines[0]) < limit, len(lines[0])
    return lines[0]


# --- submissions --------------------------------------------------------------------------------
def result_text(names=None, value="1.5") -> str:
    names = names or [h.frame_name(i) for i in range(1, FRAMES + 1)]
    return "".join(n + "\t" + "\t".join([value] * 63) + "\n" for n in names)


def write_zip(path, members):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, text in members:
            zf.writestr(name, text)
    return path


@pytest.mark.filterwarnings("ignore:Duplicate name")
@pytest.mark.parametrize(
    ("members", "message"),
    [
        # A valid result.txt, then garbage under the same name: unzip and the server read the
        # second one.
        ([("result.txt", result_text()), ("result.txt", "garbage\n")], "2 members named"),
        ([("result.txt", result_text()), ("notes.txt", "hi\n")], "1 members besides"),
        ([("result.txt", result_text()), ("extra/", "")], "1 members besides"),
    ],
)
def test_submit_check_refuses_duplicate_and_other_members(tmp_path, capsys, members, message):
    bbox = tmp_path / "BoundingBox.txt"
    bbox.write_text("".join(f"image_D{i:08d}.png 1 2 3 4\n" for i in range(1, FRAMES + 1)))
    path = write_zip(tmp_path / "s.zip", members)
    code, out, err = cli(capsys, "submit", "check", path, "--bbox-file", bbox)
    assert code == 2 and out == ""
    assert message in one_error_line(err)


def test_a_member_declaring_more_than_the_test_set_can_need_is_refused_unread(tmp_path, capsys):
    # 30 MB of one frame name deflate to 30 kB; 6 frames need at most 6 x 2048 bytes.
    bbox = tmp_path / "BoundingBox.txt"
    bbox.write_text("".join(f"image_D{i:08d}.png 1 2 3 4\n" for i in range(1, FRAMES + 1)))
    path = write_zip(tmp_path / "bomb.zip", [("result.txt", "A" * 30_000_000 + "\t1\n")])
    assert path.stat().st_size < 100_000
    code, _, err = cli(capsys, "submit", "check", path, "--bbox-file", bbox)
    assert code == 2
    assert "unpacks to 30000003 bytes" in one_error_line(err)


def test_an_error_quotes_at_most_80_characters_of_a_frame_name(tmp_path, capsys):
    bbox = tmp_path / "BoundingBox.txt"
    bbox.write_text("".join(f"image_D{i:08d}.png 1 2 3 4\n" for i in range(1, FRAMES + 1)))
    names = ["x" * 5000] + [h.frame_name(i) for i in range(2, FRAMES + 1)]
    path = write_zip(tmp_path / "s.zip", [("result.txt", result_text(names))])
    code, _, err = cli(capsys, "submit", "check", path, "--bbox-file", bbox)
    assert code == 2
    line = one_error_line(err, limit=300)
    assert "'" + "x" * 80 + "'... (5000 characters) is not of the form" in line


# --- absurd coordinates -------------------------------------------------------------------------
def test_absurd_but_finite_coordinates_are_refused_with_their_line(tmp_path, capsys):
    gt = tmp_path / "gt.txt"
    gt.write_text(result_text(value="100.0"))
    names = [h.frame_name(i) for i in range(1, FRAMES + 1)]
    pred = tmp_path / "pred.txt"
    # 63 x 1e154 made the mean error overflow to inf, printed as the non-JSON "Infinity".
    lines = result_text(value="100.0").splitlines(keepends=True)
    lines[1] = names[1] + "\t" + "\t".join(["1e154"] * 63) + "\n"
    pred.write_text("".join(lines))
    code, out, err = cli(capsys, "evaluate", "--pred", pred, "--gt", gt, "--json")
    assert code == 2 and out == ""
    line = one_error_line(err)
    assert f"{pred}:2" in line and "value 1 is '1e154', beyond +-1e+06" in line

    bbox = tmp_path / "BoundingBox.txt"
    bbox.write_text("".join(f"image_D{i:08d}.png 1 2 3 4\n" for i in range(1, FRAMES + 1)))
    huge = write_zip(tmp_path / "s.zip", [("result.txt", result_text(value="1e308"))])
    code, out, err = cli(capsys, "submit", "check", huge, "--bbox-file", bbox)
    assert code == 2 and "s.zip/result.txt:1" in one_error_line(err)
    code, _, err = cli(capsys, "submit", "hands2017", "--pred", pred, "--out", tmp_path / "o.zip",
                       "--bbox-file", bbox)  # fmt: skip
    assert code == 2 and f"{pred}:2" in one_error_line(err)
    assert not (tmp_path / "o.zip").exists()


# --- unclear messages ---------------------------------------------------------------------------
@pytest.mark.parametrize("marked", ["gt", "pred", "handbench pred"])
def test_a_byte_order_mark_is_accepted_in_prediction_and_ground_truth_files(tmp_path, capsys,
                                                                            marked):  # fmt: skip
    import json

    import numpy as np

    from handbench.evaluation.formats import write_predictions

    bom = b"\xef\xbb\xbf"
    gt, pred = tmp_path / "gt.txt", tmp_path / "pred.txt"
    gt.write_text(result_text(value="100.0"))
    if marked == "handbench pred":
        ids = [f"frame/images/image_D{i:08d}.png" for i in range(1, FRAMES + 1)]
        write_predictions(pred, ids, np.full((FRAMES, 21, 3), 101.0), dataset="hands2017",
                          layout="bighand21")  # fmt: skip
    else:
        pred.write_text(result_text(value="101.0"))
    path = gt if marked == "gt" else pred
    path.write_bytes(bom + path.read_bytes())  # the mark was taken for part of the first name
    code, out, err = cli(capsys, "evaluate", "--pred", pred, "--gt", gt, "--json")
    assert code == 0, err
    assert json.loads(out)["frames"] == FRAMES


def test_backslash_ids_in_handbench_files_are_normalised_as_in_hands2017_files(tmp_path):
    from handbench.evaluation.formats import read_joints, write_predictions

    path = tmp_path / "p.txt"
    write_predictions(path, ["training\\images\\a.png"], [[[1.0, 2.0, 300.0]] * 21],
                      dataset="hands2017", layout="bighand21")  # fmt: skip
    assert read_joints(path).frame_ids.tolist() == ["training/images/a.png"]


def test_a_joint_given_twice_is_refused(tmp_path, capsys):
    gt = tmp_path / "gt.txt"
    gt.write_text(result_text(value="100.0"))
    code, _, err = cli(capsys, "evaluate", "--pred", gt, "--gt", gt, "--joints", "0,0")
    assert code == 2
    assert "--joints: '0' names joint 0 (Wrist) again; give each joint once" in one_error_line(err)
