"""The raw-layout writers, read back with the datasets' documented rules (written out here,
independently of the writers), and the ``handbench synth`` command."""

import hashlib
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from click.testing import CliRunner

from handbench.cli import cli, main
from handbench.core.joints import NYU36, convert_joints
from handbench.errors import HandbenchError
from handbench.synth import WRITERS, write_raw
from handbench.synth.render import render_frame
from handbench.synth.writers import MARKER, PLANNERS

# Values straight from shared/spec/datasets.md, not from handbench.core.camera.
NYU_FX, NYU_FY, NYU_CX, NYU_CY = 588.03689, 587.07507, 320.0, 240.0
SR300 = (475.065948, 475.065857, 315.944855, 245.287079)
TOL = 0.6e-4  # joints are printed with 4 decimals


def _expected(dataset, **kw):
    """The frames a writer renders: per job, the list of views (depth, joints)."""
    plan = PLANNERS[dataset](**kw)
    return plan, [render_frame(job.request) for job in plan.jobs]


def _read16(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    assert img.dtype == np.uint16 and img.shape == (480, 640)
    return img


def _read_nyu_depth(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    assert not img[..., 2].any()  # red unused
    # depth_mm = (G << 8) | B; OpenCV's order is B, G, R.
    return (img[..., 1].astype(np.uint16) << 8) | img[..., 0]


def _parse_annotation(path: Path):
    """BigHand / HANDS2017 line: an image name (it may hold spaces), then 63 numbers."""
    names, values = [], []
    raw = path.read_text()
    for line in raw.splitlines():
        m = re.match(r"^(.*?\.png)\s+(.*)$", line)
        assert m, line
        nums = m.group(2).split()
        assert len(nums) == 63
        names.append(m.group(1))
        values.append(np.array(nums, dtype=float).reshape(21, 3))
    return names, np.array(values), raw


def _project(xyz, fx, fy, cx, cy):
    return np.stack([xyz[..., 0] * fx / xyz[..., 2] + cx, xyz[..., 1] * fy / xyz[..., 2] + cy], -1)


def _on_depth(depth, uv):
    """Fraction of points (pixels) that land on a pixel with depth."""
    u = np.clip(np.rint(uv[:, 0]).astype(int), 0, 639)
    v = np.clip(np.rint(uv[:, 1]).astype(int), 0, 479)
    return (depth[v, u] > 0).mean()


def _tree(root: Path) -> dict:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# --- NYU -----------------------------------------------------------------------------------------
def test_nyu_layout_reads_back_exactly(tmp_path):
    root = write_raw("nyu", tmp_path / "nyu", frames=2, seed=5, test_frames=1)
    _, views = _expected("nyu", frames=2, seed=5, test_frames=1)
    assert sorted(p.name for p in (root / "train").iterdir()) == sorted(
        [f"depth_{k}_{i:07d}.png" for k in (1, 2, 3) for i in (1, 2)] + ["joint_data.mat"]
    )
    offset = 0
    for split, n in (("train", 2), ("test", 1)):
        mat = scipy.io.loadmat(str(root / split / "joint_data.mat"))
        xyz, uvd = mat["joint_xyz"], mat["joint_uvd"]
        assert xyz.shape == (3, n, 36, 3) and uvd.shape == (3, n, 36, 3)
        assert [str(s[0]) for s in mat["joint_names"][0]] == list(NYU36.joints)
        # NYU's xyz is y-up: u = x fx / z + cx, v = cy - y fy / z, d = z.
        np.testing.assert_allclose(uvd[..., 0], xyz[..., 0] * NYU_FX / xyz[..., 2] + NYU_CX)
        np.testing.assert_allclose(uvd[..., 1], NYU_CY - xyz[..., 1] * NYU_FY / xyz[..., 2])
        np.testing.assert_allclose(uvd[..., 2], xyz[..., 2])
        for i in range(n):
            for k in range(3):
                view = views[offset + i][k]
                depth = _read_nyu_depth(root / split / f"depth_{k + 1}_{i + 1:07d}.png")
                np.testing.assert_array_equal(depth, view.depth_mm)
                j36 = convert_joints(view.joints_mm, "bighand21", "nyu36")
                np.testing.assert_allclose(xyz[k, i] * [1, -1, 1], j36, atol=1e-9)
                # The 14 evaluated joints fall on the rendered hand in every view.
                eval14 = uvd[k, i, list(NYU36.eval_subset)]
                assert _on_depth(depth, eval14[:, :2]) >= 0.7
        offset += n
    # Kinects 2 and 3 see the same hand: equal bone lengths, different camera coordinates.
    train = scipy.io.loadmat(str(root / "train" / "joint_data.mat"))["joint_xyz"]
    bone = np.linalg.norm(train[:, 0, 0] - train[:, 0, 2], axis=-1)
    np.testing.assert_allclose(bone, bone[0])
    assert not np.allclose(train[0, 0], train[1, 0])
    marker = json.loads((root / MARKER).read_text())
    assert marker["dataset"] == "nyu" and marker["images"] == 9 and marker["seed"] == 5


# --- HANDS2017 ------------------------------------------------------------------------------------
def test_hands2017_layout_reads_back_exactly(tmp_path):
    kw = dict(frames=4, seed=2, test_frames=4, train_subjects=2, unseen_subjects=2)
    root = write_raw("hands2017", tmp_path / "h17", **kw)
    _, views = _expected("hands2017", **kw)
    names, joints, raw = _parse_annotation(root / "training" / "Training_Annotation.txt")
    assert names == [f"image_D{i:08d}.png" for i in range(1, 5)]
    assert all(line.endswith("\t") for line in raw.splitlines())  # the trailing TAB
    assert raw.splitlines()[0].count("\t") == 64
    for i in range(4):
        np.testing.assert_array_equal(
            _read16(root / "training" / "images" / names[i]), views[i][0].depth_mm
        )
        np.testing.assert_allclose(joints[i], views[i][0].joints_mm, atol=TOL)
    test_names, test_joints, _ = _parse_annotation(root / "frame" / "Test_Annotation.txt")
    boxes = [ln.split() for ln in (root / "frame" / "BoundingBox.txt").read_text().splitlines()]
    assert [b[0] for b in boxes] == test_names == [f"image_D{i:08d}.png" for i in range(1, 5)]
    for i in range(4):
        depth = _read16(root / "frame" / "images" / test_names[i])
        np.testing.assert_array_equal(depth, views[4 + i][0].depth_mm)
        np.testing.assert_allclose(test_joints[i], views[4 + i][0].joints_mm, atol=TOL)
        x, y, w, h = (int(t) for t in boxes[i][1:])
        uv = _project(test_joints[i], *SR300)
        inside = (uv[:, 0] >= x) & (uv[:, 0] < x + w) & (uv[:, 1] >= y) & (uv[:, 1] < y + h)
        assert inside.mean() >= 0.95
        assert x >= 0 and y >= 0 and x + w <= 640 and y + h <= 480
        # A detector-like box: the hand's pixel extent plus a margin, not the whole image.
        span = max(np.ptp(uv[:, 0]), np.ptp(uv[:, 1]))
        assert w * h < (2.0 * span + 40) ** 2

    def pairs(path):  # "image_D00000001.png<TAB>3"
        return dict(line.split("\t") for line in path.read_text().splitlines())

    train_subj = pairs(root / "training" / "Training_Subjects.txt")
    test_subj = pairs(root / "frame" / "Test_Subjects.txt")
    assert set(train_subj.values()) == {"1", "2"}
    assert list(test_subj) == test_names
    seen = [s for s in test_subj.values() if s in train_subj.values()]
    unseen = [s for s in test_subj.values() if s not in train_subj.values()]
    assert len(seen) == 2 and len(unseen) == 2
    scales = json.loads((root / MARKER).read_text())["subject_scales"]
    train_scales = [scales[s] for s in ("1", "2")]
    for s in unseen:
        assert not min(train_scales) <= scales[s] <= max(train_scales)


# --- BigHand2.2M ----------------------------------------------------------------------------------
def test_bighand_layout_reads_back_exactly(tmp_path):
    kw = dict(frames=5, seed=1, subjects=2, view_ranges=2, missing_images=1)
    root = write_raw("bighand", tmp_path / "bh", **kw)
    plan, views = _expected("bighand", **kw)
    note = "_loc_shift_made_by_qi_20180112_v2.txt"
    ann = sorted((root / "full_annotation").rglob("*.txt"))
    assert [str(p.relative_to(root / "full_annotation")) for p in ann] == [
        f"Subject_1/1 75{note}", f"Subject_1/76 150{note}", "Subject_1/README.txt",
        f"Subject_2/1 75{note}", f"Subject_2/76 150{note}", "Subject_2/README.txt",
    ]  # fmt: skip
    expected = {job.paths[0]: v[0] for job, v in zip(plan.jobs, views, strict=True)}
    seen, unimaged = [], []
    for path in ann:
        if path.name == "README.txt":
            continue
        raw = path.read_text()
        folder = f"{path.parent.name}/{path.name.split('_')[0]}"
        for k, line in enumerate(raw.splitlines(), start=1):
            index, *numbers = line.split("\t")
            assert index == f"{k:08d}" and numbers[-1] == "" and len(numbers) == 64
            name = f"{folder}/image_D{index}.png"
            np.testing.assert_allclose(
                np.array(numbers[:-1], float).reshape(21, 3), expected[name].joints_mm, atol=TOL
            )
            if (root / name).is_file():
                np.testing.assert_array_equal(_read16(root / name), expected[name].depth_mm)
            else:
                unimaged.append(name)
            seen.append(name)
    assert sorted(seen) == sorted(expected) and len(seen) == 5
    # One folder of two frames or more has its middle frame annotated but not written.
    assert unimaged == ["Subject_1/1 75/image_D00000002.png"]
    marker = json.loads((root / "handbench_synth.json").read_text())
    assert marker["annotated_without_image"] == unimaged


# --- FHAD -----------------------------------------------------------------------------------------
def test_fhad_layout_reads_back_exactly(tmp_path):
    kw = dict(frames=5, seed=3, subjects=2, actions=["close_milk"], sequences=2)
    root = write_raw("fhad", tmp_path / "fhad", **kw)
    plan, views = _expected("fhad", **kw)
    expected = {job.paths[0]: v[0] for job, v in zip(plan.jobs, views, strict=True)}
    skeletons = sorted((root / "Hand_pose_annotation_v1_1").rglob("skeleton.txt"))
    assert len(skeletons) == 4  # 2 subjects x 1 action x 2 sequences
    total = 0
    for skel in skeletons:
        rel = skel.parent.relative_to(root / "Hand_pose_annotation_v1_1")
        rows = [ln.split(" ") for ln in skel.read_text().splitlines()]
        depth_dir = root / "Video_files" / rel / "depth"
        assert sorted(p.name for p in depth_dir.iterdir()) == [
            f"depth_{k:04d}.png" for k in range(len(rows))
        ]
        for k, row in enumerate(rows):
            assert len(row) == 64 and int(row[0]) == k  # t, then x1 y1 z1 ... x21 y21 z21
            name = f"Video_files/{rel.as_posix()}/depth/depth_{k:04d}.png"
            np.testing.assert_array_equal(_read16(root / name), expected[name].depth_mm)
            xyz = np.array(row[1:], dtype=float).reshape(21, 3)
            np.testing.assert_allclose(xyz, expected[name].joints_mm, atol=TOL)
            # Depth-camera coordinates: the joints project onto the depth image's hand.
            assert _on_depth(_read16(root / name), _project(xyz, *SR300)) >= 0.8
            total += 1
    assert total == 5
    assert {p.parent.parent.parent.name for p in skeletons} == {"Subject_1", "Subject_2"}


# --- Determinism, atomic output, refusals ---------------------------------------------------------
def test_same_seed_same_bytes_any_number_of_workers_and_other_seeds_differ(tmp_path):
    a = write_raw("hands2017", tmp_path / "a", frames=3, test_frames=2, seed=7)
    b = write_raw("hands2017", tmp_path / "b", frames=3, test_frames=2, seed=7, workers=2)
    c = write_raw("hands2017", tmp_path / "c", frames=3, test_frames=2, seed=8)
    assert _tree(a) == _tree(b)
    ta, tc = _tree(a), _tree(c)
    assert ta.keys() == tc.keys()
    assert ta["training/images/image_D00000001.png"] != tc["training/images/image_D00000001.png"]
    # Nothing but the dataset is left next to it (the staging folder is gone).
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "c"]


def test_non_empty_output_is_refused_unless_it_is_ours_and_overwrite_is_given(tmp_path):
    out = tmp_path / "out"
    write_raw("fhad", out, frames=2, seed=0, subjects=1, actions=1, sequences=1)
    with pytest.raises(HandbenchError, match="not empty"):
        write_raw("fhad", out, frames=2, seed=0)
    write_raw("fhad", out, frames=3, seed=1, subjects=1, actions=1, sequences=1, overwrite=True)
    # The old dataset was replaced, not merged.
    skeleton = out / "Hand_pose_annotation_v1_1/Subject_1/open_juice_bottle/1/skeleton.txt"
    rows = skeleton.read_text()
    assert len(rows.splitlines()) == 3
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(HandbenchError, match="not written by handbench synth"):
        write_raw("fhad", foreign, frames=2, seed=0, overwrite=True)
    assert (foreign / "notes.txt").read_text() == "keep me"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert write_raw("fhad", empty, frames=1, seed=0) == empty.resolve()


def test_bad_arguments_are_one_line_errors(tmp_path):
    with pytest.raises(HandbenchError, match="unknown dataset 'stb'"):
        write_raw("stb", tmp_path / "x", frames=1)
    with pytest.raises(HandbenchError, match="option 'test_frames' does not apply to the bighand"):
        write_raw("bighand", tmp_path / "x", frames=1, test_frames=1)
    with pytest.raises(HandbenchError, match="frames must be an integer >= 1"):
        write_raw("nyu", tmp_path / "x", frames=0)
    with pytest.raises(HandbenchError, match="seen_subjects"):
        write_raw("hands2017", tmp_path / "x", frames=1, train_subjects=1, seen_subjects=2)
    assert not (tmp_path / "x").exists()
    assert set(WRITERS) == {"nyu", "hands2017", "bighand", "fhad", "icvl", "msra"}


H17_FIRST = "frame/images/image_D00000001.png"
FHAD_FIRST = "Video_files/Subject_1/open_juice_bottle/1/depth/depth_0000.png"


# --- The command line -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("dataset", "extra", "first_image"),
    [
        ("nyu", ["--test-frames", "1"], "test/depth_1_0000001.png"),
        ("hands2017", ["--test-frames", "1", "--subjects", "1"], H17_FIRST),
        ("bighand", ["--subjects", "1"], "Subject_1/1 75/image_D00000001.png"),
        ("fhad", ["--subjects", "1"], FHAD_FIRST),
    ],
)  # fmt: skip
def test_cli_synth_writes_each_layout(tmp_path, dataset, extra, first_image):
    out = tmp_path / dataset
    args = ["synth", dataset, "--out", str(out), "--frames", "2", "--seed", "4", "-q", *extra]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert f"wrote synthetic {dataset}" in result.output and str(out) in result.output
    assert (out / first_image).is_file()
    marker = json.loads((out / MARKER).read_text())
    assert marker["seed"] == 4 and marker["dataset"] == dataset


def test_cli_no_noise_gives_exact_depth(tmp_path):
    out = tmp_path / "h"
    args = ["synth", "hands2017", "--out", str(out), "--frames", "1", "--test-frames", "1",
            "--no-noise", "--no-background", "-q"]  # fmt: skip
    assert CliRunner().invoke(cli, args).exit_code == 0
    plan = PLANNERS["hands2017"](frames=1, test_frames=1, noise=False, background=False)
    (view,) = render_frame(plan.jobs[0].request)
    depth = _read16(out / "training/images/image_D00000001.png")
    np.testing.assert_array_equal(depth, view.depth_mm)
    # Exact depth: every pixel with data belongs to the hand or forearm, and nothing is missing
    # inside the silhouette.
    assert np.array_equal(depth > 0, view.labels >= 0)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["synth", "stb", "--out", "X"], "unknown dataset 'stb'"),
        (["synth", "bighand", "--out", "X", "--test-frames", "3"], "--test-frames does not apply"),
        (["synth", "fhad", "--out", "X", "--frames", "-1"], "frames must be an integer >= 1"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, message):
    argv = [str(tmp_path / "out") if a == "X" else a for a in argv]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()
