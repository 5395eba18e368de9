"""Write synthetic frames in the exact raw on-disk layouts of NYU, HANDS2017, BigHand2.2M, FHAD.

The layouts are those of shared/spec/datasets.md, so the corpus readers read them unchanged:

NYU (``write_nyu``)::

    train/depth_{k}_{NNNNNNN}.png     k = Kinect 1 (front), 2, 3 (side views of the same pose)
    train/joint_data.mat              joint_uvd, joint_xyz (3, N, 36, 3); joint_names (1x36 cell)
    test/...                          the same

HANDS2017 (``write_hands2017``)::

    training/images/image_D00000001.png ...        16-bit depth, mm
    training/Training_Annotation.txt               name TAB x1 TAB y1 TAB z1 ... z21 TAB
    training/Training_Subjects.txt                 name TAB subject   (handbench extension)
    frame/images/image_D00000001.png ...
    frame/BoundingBox.txt                          name x y w h       (pixels, top-left corner)
    frame/Test_Annotation.txt                      the training line format (name UNCONFIRMED)
    frame/Test_Subjects.txt                        name TAB subject   (handbench extension)

BigHand2.2M (``write_bighand``)::

    Subject_1/1 75/image_D00000001.png ...         one folder per viewpoint range
    full_annotation/Subject_1/1 75.txt             Subject_1/1 75/image_D00000001.png TAB 63 TAB

FHAD (``write_fhad``)::

    Video_files/Subject_1/open_juice_bottle/1/depth/depth_0000.png ...
    Hand_pose_annotation_v1/Subject_1/open_juice_bottle/1/skeleton.txt     t x1 y1 z1 ... z21

Every file is written atomically inside a staging folder next to the output, which replaces the
output in one rename when everything is written, together with ``handbench_synth.json`` (how the
data was made). An existing non-empty output is refused, unless ``overwrite=True`` and it holds
that file (it was written by this module).

Every frame is a deterministic function of the seed, the split and its index
(:class:`handbench.synth.render.FrameRequest`), so the same call gives the same bytes, with any
number of ``workers``.
"""

from __future__ import annotations

import contextlib
import inspect
import io
import json
import os
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from handbench.core.atomic import atomic_write_bytes, atomic_write_text
from handbench.core.camera import CAMERAS, canonical_to_native, xyz_to_uvd
from handbench.core.joints import NYU36, convert_joints
from handbench.errors import HandbenchError
from handbench.synth import hand as H
from handbench.synth.render import SENSORS, FrameRequest, assign_subjects, render_frame

#: The file that marks (and describes) a folder written by this module.
MARKER = "handbench_synth.json"
#: Decimals of every coordinate in the text annotations (0.1 um: far below any error that matters).
DECIMALS = 4

# --- Text formats --------------------------------------------------------------------------------
#: BigHand / HANDS2017 annotation line: name, 63 numbers, each followed by a TAB (so the line
#: ends in a trailing TAB). UNCONFIRMED for the real releases; readers split on any whitespace.
ANNOTATION_SEPARATOR = "\t"
ANNOTATION_TRAILING_SEPARATOR = True
#: The HANDS2017 test ground truth's file name (released 12/2019; name UNCONFIRMED).
HANDS2017_TEST_ANNOTATION = "Test_Annotation.txt"
#: handbench extensions (not in the real release): the subject of every frame.
HANDS2017_TEST_SUBJECTS = "Test_Subjects.txt"
HANDS2017_TRAIN_SUBJECTS = "Training_Subjects.txt"
#: BigHand2.2M's viewpoint-range folders of one subject, as in the real release.
BIGHAND_VIEW_RANGES = ("1 75", "76 150", "151 225", "226 300", "301 375", "376 450", "451 496")
#: Real FHAD action names (a few of its 45).
FHAD_ACTIONS = ("open_juice_bottle", "close_milk", "put_tea_bag", "flip_sponge")
#: Yaw (degrees) of NYU's side Kinects 2 and 3 about the hand, relative to the front Kinect 1.
NYU_SIDE_VIEW_DEG = 50.0
#: NYU test frames from this 1-based index on show subject "2" (the real rule, see datasets.md).
NYU_TEST_SUBJECT2_FROM = 2441
#: Hand scales of NYU's two subjects (subject 2 has a smaller hand).
NYU_SCALES = {"1": 1.0, "2": 0.88}
#: Default HANDS2017 scales: training subjects inside, unseen test subjects outside this band.
HANDS2017_TRAIN_SCALE_RANGE = (0.93, 1.07)
HANDS2017_UNSEEN_SCALES = (0.84, 1.16, 0.87, 1.13, 0.81, 1.19, 0.89, 1.11)
#: Detector-like margin of the HANDS2017 test boxes: this fraction of the hand's larger side plus
#: a few pixels, each side jittered by up to BBOX_JITTER_PX.
BBOX_MARGIN = 0.12
BBOX_MARGIN_PX = 4
BBOX_JITTER_PX = 3

# Stream ids (see FrameRequest): independent frame sequences per split.
_STREAMS = {"nyu/train": 11, "nyu/test": 12, "hands2017/train": 21, "hands2017/test": 22,
            "bighand": 31, "fhad": 41}  # fmt: skip


def format_annotation_line(name: str, joints_mm: np.ndarray) -> str:
    """``name`` then the 63 coordinates x1 y1 z1 ... (BigHand / HANDS2017 line), with newline.

    Example (numbers shortened)::

        image_D00000001.png\\t-12.3456\\t40.1234\\t512.0000\\t...\\t
    """
    sep = ANNOTATION_SEPARATOR
    body = sep.join(f"{v:.{DECIMALS}f}" for v in np.asarray(joints_mm).reshape(-1))
    return name + sep + body + (sep if ANNOTATION_TRAILING_SEPARATOR else "") + "\n"


def format_fhad_line(t: int, joints_mm: np.ndarray) -> str:
    """FHAD skeleton.txt row: ``t x1 y1 z1 ... x21 y21 z21`` (64 space-separated columns)."""
    return f"{t}" + "".join(f" {v:.{DECIMALS}f}" for v in np.asarray(joints_mm).reshape(-1)) + "\n"


# --- Jobs ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrameJob:
    """One frame to render and the file(s) it goes to.

    Attributes:
        request: what to render (one view per path).
        paths: the depth image of each view, relative to the dataset root (POSIX).
        encoding: ``"nyu"`` (3 x 8-bit, depth = (G << 8) | B) or ``"png16"`` (16-bit mm).
        bbox: also compute the HANDS2017 detector-like box of the hand.
    """

    request: FrameRequest
    paths: tuple[str, ...]
    encoding: str = "png16"
    bbox: bool = False


@dataclass
class JobResult:
    """What a rendered job hands back: per view joints (21, 3) mm and boxes (x, y, w, h)."""

    joints_mm: list
    bbox_px: list = field(default_factory=list)


@dataclass
class Plan:
    """Everything a writer will write: frame jobs and a function writing the annotations.

    Attributes:
        dataset: the layout's name.
        jobs: the frames, in file order.
        finish: ``finish(root, results)`` writes the annotation files from the job results
            (one :class:`JobResult` per job, in order).
        entries: the top-level names the layout creates (for messages and checks).
        summary: what goes into the marker file (counts, subjects, options).
    """

    dataset: str
    jobs: list
    finish: Callable
    entries: tuple
    summary: dict


def encode_nyu_png(depth_mm: np.ndarray) -> bytes:
    """NYU's depth PNG: 3 channels, depth = (G << 8) | B, R = 0 (OpenCV order: B, G, R)."""
    img = np.zeros((*depth_mm.shape, 3), dtype=np.uint8)
    img[..., 0] = depth_mm & 0xFF  # blue: low byte
    img[..., 1] = depth_mm >> 8  # green: high byte
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def encode_png16(depth_mm: np.ndarray) -> bytes:
    """A single-channel 16-bit PNG of depth in mm."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(depth_mm, dtype=np.uint16))
    assert ok
    return buf.tobytes()


def hand_bbox(labels: np.ndarray, rng: np.random.Generator) -> tuple[int, int, int, int]:
    """A detector-like box (x, y, w, h) in pixels around the hand's pixels (labels 0-5).

    The tight box of the hand pixels, grown by ``BBOX_MARGIN`` of its larger side plus
    ``BBOX_MARGIN_PX``, each side moved by up to ``BBOX_JITTER_PX`` at random, clipped to the image.
    """
    hgt, wid = labels.shape
    vs, us = np.nonzero((labels >= 0) & (labels <= 5))
    if len(us) == 0:
        return (0, 0, wid, hgt)
    x0, x1, y0, y1 = us.min(), us.max() + 1, vs.min(), vs.max() + 1
    m = BBOX_MARGIN * max(x1 - x0, y1 - y0) + BBOX_MARGIN_PX
    j = rng.integers(-BBOX_JITTER_PX, BBOX_JITTER_PX + 1, 4)
    x0 = int(np.clip(round(x0 - m + j[0]), 0, wid - 1))
    y0 = int(np.clip(round(y0 - m + j[1]), 0, hgt - 1))
    x1 = int(np.clip(round(x1 + m + j[2]), x0 + 1, wid))
    y1 = int(np.clip(round(y1 + m + j[3]), y0 + 1, hgt))
    return (x0, y0, x1 - x0, y1 - y0)


def render_job(job: FrameJob) -> tuple[list, JobResult]:
    """Render a job: the encoded image bytes of each view and the :class:`JobResult`."""
    views = render_frame(job.request)
    encode = encode_nyu_png if job.encoding == "nyu" else encode_png16
    blobs = [encode(v.depth_mm) for v in views]
    result = JobResult(joints_mm=[v.joints_mm for v in views])
    if job.bbox:
        req = job.request
        seq = np.random.SeedSequence(req.seed, spawn_key=(req.stream, req.index, 3, 0))
        result.bbox_px = [hand_bbox(v.labels, np.random.default_rng(seq)) for v in views]
    return blobs, result


def _run_job(root: str, job: FrameJob) -> JobResult:
    blobs, result = render_job(job)
    for rel, blob in zip(job.paths, blobs, strict=True):
        atomic_write_bytes(os.path.join(root, rel), blob)
    return result


def _run_chunk(root: str, jobs: list) -> list:
    return [_run_job(root, j) for j in jobs]


def _request(seed, stream, index, subject, scale, camera_name, noise, background, views=(0.0,)):
    return FrameRequest(
        seed=int(seed), stream=stream, index=index, subject=str(subject), scale=float(scale),
        camera=CAMERAS[camera_name], sensor=SENSORS[camera_name] if noise else None,
        background=bool(background), views_deg=tuple(views),
    )  # fmt: skip


def _subject_scales(ids: list[str], given) -> dict[str, float]:
    default = [H.default_subject_scale(s) for s in ids]
    return dict(zip(ids, _scales("subject_scales", given, default, len(ids)), strict=True))


def _count(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise HandbenchError(f"{name} must be an integer >= {minimum}, not {value!r}")
    return int(value)


def _scales(name: str, given, default: Sequence[float], n: int) -> list[float]:
    if given is None:
        return [float(s) for s in default[:n]]
    given = [float(s) for s in given]
    if len(given) != n:
        raise HandbenchError(f"{name} has {len(given)} values for {n} subjects; give one each")
    return given


# --- NYU ------------------------------------------------------------------------------------------
def plan_nyu(
    *,
    frames: int,
    seed: int = 0,
    test_frames: int | None = None,
    noise: bool = True,
    background: bool = True,
    side_view_deg: float = NYU_SIDE_VIEW_DEG,
    test_subject2_from: int = NYU_TEST_SUBJECT2_FROM,
) -> Plan:
    """The NYU layout: ``frames`` training poses and ``test_frames`` test poses, 3 Kinects each.

    Each pose is rendered from the front (Kinect 1) and from two side cameras turned by
    +-``side_view_deg`` about the palm centre; each view's joints are in its own camera frame.
    Training shows subject "1"; test frames from index ``test_subject2_from`` on show subject "2"
    (a smaller hand), as in the real test set.
    """
    frames = _count("frames", frames)
    test_frames = max(1, frames // 4) if test_frames is None else _count("test_frames", test_frames)
    views = (0.0, float(side_view_deg), -float(side_view_deg))
    jobs = []
    for split, n in (("train", frames), ("test", test_frames)):
        for i in range(n):
            subject = "2" if split == "test" and i + 1 >= test_subject2_from else "1"
            req = _request(seed, _STREAMS[f"nyu/{split}"], i, subject, NYU_SCALES[subject],
                           "nyu", noise, background, views)  # fmt: skip
            paths = tuple(f"{split}/depth_{k}_{i + 1:07d}.png" for k in (1, 2, 3))
            jobs.append(FrameJob(req, paths, encoding="nyu"))

    def finish(root: Path, results: list[JobResult]) -> None:
        import scipy.io  # only the NYU writer needs it

        cam = CAMERAS["nyu"]
        start = 0
        for split, n in (("train", frames), ("test", test_frames)):
            bh = np.array([r.joints_mm for r in results[start : start + n]])  # (N, 3, 21, 3)
            start += n
            j36 = convert_joints(bh, "bighand21", "nyu36").transpose(1, 0, 2, 3)  # (3, N, 36, 3)
            buf = io.BytesIO()
            names = np.empty((1, NYU36.num_joints), dtype=object)
            names[0, :] = list(NYU36.joints)
            scipy.io.savemat(
                buf,
                {
                    "joint_uvd": xyz_to_uvd(j36, cam),  # (u, v) pixels, d mm
                    "joint_xyz": canonical_to_native(j36, cam),  # NYU's own xyz: y up
                    "joint_names": names,
                },
                do_compression=True,
            )
            atomic_write_bytes(root / split / "joint_data.mat", buf.getvalue())

    summary = {"train_frames": frames, "test_frames": test_frames, "views": 3,
               "side_view_deg": side_view_deg, "subjects": {"train": ["1"], "test": ["1", "2"]},
               "subject_scales": NYU_SCALES, "test_subject2_from": test_subject2_from}  # fmt: skip
    return Plan("nyu", jobs, finish, ("train", "test"), summary)


# --- HANDS2017 -----------------------------------------------------------------------------------
def plan_hands2017(
    *,
    frames: int,
    seed: int = 0,
    test_frames: int | None = None,
    train_subjects: int = 5,
    unseen_subjects: int = 5,
    seen_subjects: int | None = None,
    unseen_fraction: float = 0.5,
    train_scales: Sequence[float] | None = None,
    unseen_scales: Sequence[float] | None = None,
    noise: bool = True,
    background: bool = True,
) -> Plan:
    """The HANDS2017 frame-task layout, with seen and unseen test subjects.

    Training frames show subjects "1".."train_subjects" (scales spread over
    ``HANDS2017_TRAIN_SCALE_RANGE``). Test frames: the first ``1 - unseen_fraction`` show the
    first ``seen_subjects`` training subjects (same hands: "seen"), the rest new subjects
    numbered after them with scales outside the training band (``HANDS2017_UNSEEN_SCALES``:
    "unseen"). Each split's frames go to its subjects in contiguous blocks.
    """
    frames = _count("frames", frames)
    test_frames = max(1, frames // 4) if test_frames is None else _count("test_frames", test_frames)
    n_train = _count("train_subjects", train_subjects)
    n_unseen = _count("unseen_subjects", unseen_subjects, minimum=0)
    n_seen = n_train if seen_subjects is None else _count("seen_subjects", seen_subjects, 0)
    if n_seen > n_train:
        raise HandbenchError(f"seen_subjects ({n_seen}) exceeds train_subjects ({n_train})")
    if not 0.0 <= float(unseen_fraction) <= 1.0:
        raise HandbenchError(f"unseen_fraction must be in [0, 1], not {unseen_fraction}")
    if n_seen + n_unseen == 0:
        raise HandbenchError("the test split needs subjects: seen_subjects + unseen_subjects > 0")
    lo, hi = HANDS2017_TRAIN_SCALE_RANGE
    default_train = np.round(np.linspace(lo, hi, n_train) if n_train > 1 else [1.0], 4)
    t_scales = _scales("train_scales", train_scales, list(default_train), n_train)
    default_unseen = [HANDS2017_UNSEEN_SCALES[j % len(HANDS2017_UNSEEN_SCALES)]
                      for j in range(n_unseen)]  # fmt: skip
    u_scales = _scales("unseen_scales", unseen_scales, default_unseen, n_unseen)
    train_ids = [str(k + 1) for k in range(n_train)]
    unseen_ids = [str(n_train + k + 1) for k in range(n_unseen)]
    scales = dict(zip(train_ids, t_scales, strict=True)) | dict(
        zip(unseen_ids, u_scales, strict=True)
    )
    n_unseen_frames = round(test_frames * float(unseen_fraction)) if n_unseen else 0
    if n_seen == 0:
        n_unseen_frames = test_frames
    test_subjects = (
        assign_subjects(test_frames - n_unseen_frames, train_ids[:n_seen])
        if (test_frames - n_unseen_frames)
        else []
    )
    if n_unseen_frames:
        test_subjects += assign_subjects(n_unseen_frames, unseen_ids)
    splits = {
        "train": ("training", assign_subjects(frames, train_ids)),
        "test": ("frame", test_subjects),
    }
    jobs = []
    for split, (folder, subjects) in splits.items():
        for i, subj in enumerate(subjects):
            req = _request(seed, _STREAMS[f"hands2017/{split}"], i, subj, scales[subj],
                           "hands2017", noise, background)  # fmt: skip
            jobs.append(FrameJob(req, (f"{folder}/images/image_D{i + 1:08d}.png",),
                                 bbox=split == "test"))  # fmt: skip

    def finish(root: Path, results: list[JobResult]) -> None:
        n = len(splits["train"][1])
        for split, (folder, subjects) in splits.items():
            res = results[:n] if split == "train" else results[n:]
            names = [f"image_D{i + 1:08d}.png" for i in range(len(subjects))]
            ann = "".join(
                format_annotation_line(nm, r.joints_mm[0]) for nm, r in zip(names, res, strict=True)
            )
            subj = "".join(f"{nm}\t{s}\n" for nm, s in zip(names, subjects, strict=True))
            if split == "train":
                atomic_write_text(root / folder / "Training_Annotation.txt", ann)
                atomic_write_text(root / folder / HANDS2017_TRAIN_SUBJECTS, subj)
            else:
                # frame/BoundingBox.txt: "image_D00000001.png 251 173 118 131"
                box = "".join(
                    "{} {} {} {} {}\n".format(nm, *r.bbox_px[0])
                    for nm, r in zip(names, res, strict=True)
                )
                atomic_write_text(root / folder / "BoundingBox.txt", box)
                atomic_write_text(root / folder / HANDS2017_TEST_ANNOTATION, ann)
                atomic_write_text(root / folder / HANDS2017_TEST_SUBJECTS, subj)

    summary = {"train_frames": frames, "test_frames": test_frames,
               "subjects": {"train": train_ids, "test_seen": train_ids[:n_seen],
                            "test_unseen": unseen_ids},
               "subject_scales": scales, "unseen_test_frames": n_unseen_frames}  # fmt: skip
    return Plan("hands2017", jobs, finish, ("training", "frame"), summary)


# --- BigHand2.2M ----------------------------------------------------------------------------------
def plan_bighand(
    *,
    frames: int,
    seed: int = 0,
    subjects: int = 10,
    view_ranges: int = len(BIGHAND_VIEW_RANGES),
    subject_scales: Sequence[float] | None = None,
    noise: bool = True,
    background: bool = True,
) -> Plan:
    """The BigHand2.2M layout: ``Subject_<n>/<a> <b>/`` folders and ``full_annotation/``.

    Frames go to subjects "1".."subjects" in contiguous blocks (the default 10 subjects include
    the BigHand reader's default test subjects 9 and 10), and within a subject to its first
    ``view_ranges`` viewpoint-range folders (:data:`BIGHAND_VIEW_RANGES`) in blocks; image
    numbers restart at 1 in each folder. Folders without frames are not created.
    """
    frames = _count("frames", frames)
    n_subj = _count("subjects", subjects)
    n_views = _count("view_ranges", view_ranges)
    if n_views > len(BIGHAND_VIEW_RANGES):
        raise HandbenchError(f"view_ranges must be <= {len(BIGHAND_VIEW_RANGES)}, not {n_views}")
    ids = [str(k + 1) for k in range(n_subj)]
    scales = _subject_scales(ids, subject_scales)
    per_frame = assign_subjects(frames, ids)
    groups: dict[tuple[str, str], list[int]] = {}
    jobs = []
    for s in ids:
        idx = [i for i, p in enumerate(per_frame) if p == s]
        folders = assign_subjects(len(idx), BIGHAND_VIEW_RANGES[:n_views])
        for i, folder in zip(idx, folders, strict=True):
            members = groups.setdefault((s, folder), [])
            members.append(i)
            rel = f"Subject_{s}/{folder}/image_D{len(members):08d}.png"
            req = _request(seed, _STREAMS["bighand"], i, s, scales[s], "bighand", noise,
                           background)  # fmt: skip
            jobs.append(FrameJob(req, (rel,)))

    def finish(root: Path, results: list[JobResult]) -> None:
        by_index = {job.request.index: (job, r) for job, r in zip(jobs, results, strict=True)}
        for (s, folder), members in groups.items():
            # "Subject_1/1 75/image_D00000001.png\t-12.3456\t...\t"
            text = "".join(
                format_annotation_line(by_index[i][0].paths[0], by_index[i][1].joints_mm[0])
                for i in members
            )
            atomic_write_text(root / "full_annotation" / f"Subject_{s}" / f"{folder}.txt", text)

    summary = {"frames": frames, "subjects": ids, "subject_scales": scales,
               "folders": {f"Subject_{s}/{f}": len(m) for (s, f), m in groups.items()}}  # fmt: skip
    entries = (*(f"Subject_{s}" for s in ids), "full_annotation")
    return Plan("bighand", jobs, finish, entries, summary)


# --- FHAD -----------------------------------------------------------------------------------------
def plan_fhad(
    *,
    frames: int,
    seed: int = 0,
    subjects: int = 6,
    actions: int | Sequence[str] = 2,
    sequences: int = 2,
    subject_scales: Sequence[float] | None = None,
    noise: bool = True,
    background: bool = True,
) -> Plan:
    """The FHAD layout: ``Video_files/`` depth and ``Hand_pose_annotation_v1/`` skeletons.

    Subjects "1".."subjects" (FHAD has 6), ``actions`` real action names (a count takes the first
    of :data:`FHAD_ACTIONS`), ``sequences`` numbered sequences per action. Frames are spread as
    evenly as possible over the sequences, taken in the order (sequence, action, subject) so that
    a few frames already cover every subject; sequences without frames are not created.
    """
    frames = _count("frames", frames)
    n_subj = _count("subjects", subjects)
    n_seq = _count("sequences", sequences)
    if isinstance(actions, (int, np.integer)) and not isinstance(actions, bool):
        n_act = _count("actions", actions)
        if n_act > len(FHAD_ACTIONS):
            raise HandbenchError(
                f"actions must be <= {len(FHAD_ACTIONS)} or a list of names, not {n_act}"
            )
        action_names = list(FHAD_ACTIONS[:n_act])
    else:
        action_names = [str(a) for a in actions]
        bad = [a for a in action_names if not a or "/" in a or a.strip() != a]
        if not action_names or bad:
            raise HandbenchError(f"actions must be non-empty folder names, not {actions!r}")
    ids = [str(k + 1) for k in range(n_subj)]
    scales = _subject_scales(ids, subject_scales)
    order = [(s, a, str(q + 1)) for q in range(n_seq) for a in action_names for s in ids]
    counts = [frames // len(order) + (1 if k < frames % len(order) else 0)
              for k in range(len(order))]  # fmt: skip
    seqs = [(key, c) for key, c in zip(order, counts, strict=True) if c > 0]
    jobs = []
    index = 0
    for (s, a, q), c in seqs:
        for t in range(c):
            rel = f"Video_files/Subject_{s}/{a}/{q}/depth/depth_{t:04d}.png"
            req = _request(seed, _STREAMS["fhad"], index, s, scales[s], "fhad", noise,
                           background)  # fmt: skip
            jobs.append(FrameJob(req, (rel,)))
            index += 1

    def finish(root: Path, results: list[JobResult]) -> None:
        k = 0
        for (s, a, q), c in seqs:
            # "0 -12.3456 40.1234 512.0000 ..." : frame t, then 63 coordinates.
            text = "".join(format_fhad_line(t, results[k + t].joints_mm[0]) for t in range(c))
            k += c
            path = root / "Hand_pose_annotation_v1" / f"Subject_{s}" / a / q / "skeleton.txt"
            atomic_write_text(path, text)

    summary = {"frames": frames, "subjects": ids, "actions": action_names,
               "sequences": n_seq, "subject_scales": scales,
               "sequence_frames": {f"Subject_{s}/{a}/{q}": c for (s, a, q), c in seqs}}  # fmt: skip
    return Plan("fhad", jobs, finish, ("Video_files", "Hand_pose_annotation_v1"), summary)


#: Layout planners by dataset name.
PLANNERS: dict[str, Callable[..., Plan]] = {
    "nyu": plan_nyu, "hands2017": plan_hands2017, "bighand": plan_bighand, "fhad": plan_fhad,
}  # fmt: skip


# --- Writing -------------------------------------------------------------------------------------
def _check_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise HandbenchError(f"{out} exists and is not a folder; choose another output folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise HandbenchError(
                f"{out} exists and is not empty; choose a new output folder or overwrite it"
                " (--overwrite)"
            )
        if not (out / MARKER).is_file():
            raise HandbenchError(
                f"{out} is not empty and was not written by handbench synth (no {MARKER});"
                " refusing to overwrite it: choose a new or empty output folder"
            )


def execute_plan(
    plan: Plan,
    out_dir: str | os.PathLike,
    *,
    overwrite: bool = False,
    progress: bool = False,
    workers: int = 1,
    meta: dict | None = None,
) -> Path:
    """Render and write a :class:`Plan` into ``out_dir`` (staged, then one rename).

    Args:
        plan: from one of :data:`PLANNERS`.
        out_dir: the dataset root to create.
        overwrite: replace an ``out_dir`` that an earlier run of this module wrote.
        progress: show a progress bar (tqdm) on stderr.
        workers: processes rendering in parallel (the output is the same for any number).
        meta: extra entries for the marker file.

    Returns:
        The output folder.
    """
    from handbench import __version__
    from handbench.core.progress import progress_bar

    out = Path(out_dir).expanduser().resolve()
    _check_out_dir(out, overwrite)
    workers = _count("workers", workers)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.synth-partial"
    if stage.exists():
        shutil.rmtree(stage)  # left by an interrupted run of this function
    stage.mkdir()
    try:
        results: list[JobResult] = []
        with progress_bar(total=len(plan.jobs), unit="frame", disable=not progress,
                          desc=f"synth {plan.dataset}") as bar:  # fmt: skip
            if workers == 1:
                for job in plan.jobs:
                    results.append(_run_job(str(stage), job))
                    bar.update(1)
            else:
                size = max(1, min(32, len(plan.jobs) // (workers * 4)))
                chunks = [plan.jobs[k : k + size] for k in range(0, len(plan.jobs), size)]
                # spawn, not fork: the caller may hold threads (torch, BLAS) that fork breaks.
                with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
                    for chunk_results in pool.map(_run_chunk, [str(stage)] * len(chunks), chunks):
                        results.extend(chunk_results)
                        bar.update(len(chunk_results))
        plan.finish(stage, results)
        marker = {
            "generator": "handbench synth",
            "version": __version__,
            "dataset": plan.dataset,
            "camera": asdict(plan.jobs[0].request.camera) if plan.jobs else None,
            "sensor": (lambda s: asdict(s) if s else None)(plan.jobs[0].request.sensor)
            if plan.jobs
            else None,
            "images": sum(len(j.paths) for j in plan.jobs),
            **plan.summary,
            **(meta or {}),
        }
        atomic_write_text(stage / MARKER, json.dumps(marker, indent=2, sort_keys=True) + "\n")
        if out.exists():
            if any(out.iterdir()):
                old = out.parent / f".{out.name}.synth-old"
                if old.exists():
                    shutil.rmtree(old)
                os.replace(out, old)
                os.replace(stage, out)
                shutil.rmtree(old)
                return out
            out.rmdir()
        os.replace(stage, out)
    except BaseException:
        with contextlib.suppress(OSError):
            shutil.rmtree(stage)
        raise
    return out


def _writer(dataset: str):
    planner = PLANNERS[dataset]

    def write(
        out_dir: str | os.PathLike,
        *,
        frames: int,
        seed: int = 0,
        overwrite: bool = False,
        progress: bool = False,
        workers: int = 1,
        **options,
    ) -> Path:
        plan = planner(frames=frames, seed=seed, **options)
        meta = {"seed": int(seed), "options": {k: _jsonable(v) for k, v in options.items()}}
        return execute_plan(
            plan, out_dir, overwrite=overwrite, progress=progress, workers=workers, meta=meta
        )

    params = [
        inspect.Parameter("out_dir", inspect.Parameter.POSITIONAL_OR_KEYWORD),
        *[p for p in inspect.signature(planner).parameters.values()],
        *[
            inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=d)
            for n, d in (("overwrite", False), ("progress", False), ("workers", 1))
        ],
    ]
    write.__signature__ = inspect.Signature(params, return_annotation=Path)
    write.__name__ = write.__qualname__ = f"write_{dataset}"
    write.__doc__ = (
        f"Write a synthetic {dataset} dataset in its raw layout into ``out_dir``.\n\n"
        f"Options as :func:`plan_{dataset}`, plus ``overwrite``, ``progress`` and ``workers``"
        f" (see :func:`execute_plan`).\n\n{inspect.getdoc(planner)}\n\n"
        "Returns:\n    The output folder."
    )
    return write


def _jsonable(v):
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


write_nyu = _writer("nyu")
write_hands2017 = _writer("hands2017")
write_bighand = _writer("bighand")
write_fhad = _writer("fhad")

#: The raw-layout writers by dataset name: ``WRITERS[name](out_dir, frames=..., seed=...)``.
WRITERS: dict[str, Callable[..., Path]] = {
    "nyu": write_nyu, "hands2017": write_hands2017, "bighand": write_bighand, "fhad": write_fhad,
}  # fmt: skip


def writer_options(dataset: str) -> tuple[str, ...]:
    """The keyword options that :func:`write_raw` accepts for ``dataset``."""
    sig = inspect.signature(WRITERS[dataset])
    return tuple(n for n in sig.parameters if n not in ("out_dir", "frames", "seed"))


def write_raw(
    dataset: str, out_dir: str | os.PathLike, *, frames: int, seed: int = 0, **options
) -> Path:
    """Write a synthetic dataset in ``dataset``'s exact raw layout.

    Args:
        dataset: one of :data:`WRITERS` (``nyu``, ``hands2017``, ``bighand``, ``fhad``).
        out_dir: the dataset root to create (refused when it exists and is not empty, unless
            ``overwrite=True`` and an earlier run wrote it).
        frames: frames to write (NYU, HANDS2017: of the training split; ``test_frames`` sets
            the test split, default a quarter).
        seed: the seed; the same arguments give the same bytes.
        **options: the dataset's options (see :func:`writer_options` and ``plan_<dataset>``):
            ``noise``, ``background``, ``overwrite``, ``progress``, ``workers`` for all.

    Returns:
        The output folder.

    Example:
        >>> root = write_raw("hands2017", "/tmp/h17", frames=8, test_frames=4, seed=0)
        ... # doctest: +SKIP
    """
    if dataset not in WRITERS:
        raise HandbenchError(
            f"unknown dataset {dataset!r} for synth: choose one of {', '.join(WRITERS)}"
        )
    known = writer_options(dataset)
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise HandbenchError(
            f"option {unknown[0]!r} does not apply to the {dataset} writer; its options are "
            f"{', '.join(known)}"
        )
    return WRITERS[dataset](out_dir, frames=frames, seed=seed, **options)
