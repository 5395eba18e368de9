"""The generic prepare pipeline: frame records -> a prepared store.

Per frame (:func:`prepare_frame`): decode the depth image, find the reference centre (ground
truth, a centre file, a bounding box or the depth centre of mass), crop the cube around it,
take the centroid ``c`` of the cropped points, sample ``num_points`` of them, and map points and
joints into the normalised frame (view normalisation, paper eq. 1; docs/preprocessing.md).
A store's frames are decoded only down to their crop's last row where the corpus's
``load_depth`` can (:func:`_load_for_crop`); the crop is the same.

Around that (:func:`prepare_store`):

- **Deterministic.** Frame k's random generator is seeded from ``(config.seed, k)``, so the
  store is the same array for array whatever the number of workers, the order chunks finish in,
  the sharding or the interruptions, and two runs of the same command write byte-identical
  stores (a store holds no time stamp; ``handbench info`` shows when its files were written).
- **Resumable and atomic.** The store is created, *incomplete*, with its full frame list (under a
  temporary name, then renamed into place, so no half-created store is ever seen). Frames
  are processed in chunks of ``chunk_frames`` (the zarr chunk size; 256, or
  ``$HANDBENCH_CHUNK_FRAMES`` for a new store); a chunk's ``done`` flag (its
  own file) is written only after all of its arrays are. A run killed at any point (even
  SIGKILL) is resumed by rerunning the same command: finished chunks are kept, the others are
  redone. Only a run that has every chunk marks the store ``complete``;
  :func:`handbench.storage.open_prepared` refuses an incomplete store.
- **Idempotent.** A complete store with the same configuration and inputs is left alone
  ("already prepared"); a different configuration is an error suggesting ``--overwrite``.
- **Parallel.** ``workers > 1`` runs chunks in worker processes (each writes its own chunks).
- **Sharded.** ``shard=(i, n)`` prepares the i-th of n disjoint, contiguous slices of the chunks
  into the same store, so cluster array jobs run side by side; :func:`finalize_store` then checks
  that every frame is present exactly once and marks the store complete.
- **Locked.** A second run into the same store fails at once with the pid of the first
  (``fcntl.flock``, released by the kernel when a process dies); shard runs take a shared store
  lock plus their own shard lock, so different shards run together.
- **Errors.** ``on_error="raise"``: the first unusable frame stops the run with one line naming
  the file and frame and suggesting ``--on-error skip``; ``"skip"``: such frames stay in the
  store with ``valid = False`` and their reason, and ``frames in = valid + skipped``.
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import functools
import hashlib
import inspect
import json
import math
import multiprocessing
import os
import select
import shutil
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handbench import __version__
from handbench.core.atomic import exchange_paths, write_error
from handbench.core.camera import Intrinsics
from handbench.core.records import CorpusSpec, FrameRecord
from handbench.errors import HandbenchError, InputFormatError, quote
from handbench.preprocess.crop import (
    CENTER_SOURCES,
    FAST_CROP_DTYPES,
    bbox_pixel_box,
    center_from_bbox,
    center_from_joints,
    center_of_mass,
    crop_cube,
    crop_pixels,
    cube_pixel_box,
)
from handbench.preprocess.sampling import SAMPLING_METHODS, random_indices, sample_indices
from handbench.preprocess.viewnorm import NORM_SCALE_MM, normalise
from handbench.storage import store as st

ON_ERROR = ("raise", "skip")
#: The per-frame generators (:func:`frame_rng`), recorded in a store: a store begun with other
#: generators (an earlier handbench) is not resumed, which would mix two samplings in it.
SAMPLER = "philox key=SeedSequence(seed) counter=(0,0,frame,0)"
#: The reason recorded for a frame a centre file marks ``invalid``.
INVALID_CENTER_REASON = "the centre file marks this frame invalid"


@dataclass(frozen=True, kw_only=True)
class PrepareConfig:
    """Everything that decides a prepared store's content; hashed and stored in it.

    Attributes:
        dataset: corpus name (``nyu`` ...).
        split: split name.
        cube_mm: crop cube edge (mm).
        depth_range_mm: (near, far) depths kept (mm).
        center_source: ``"gt"`` (mean of the ground-truth joints), ``"file"`` (a centre file,
            passed to :func:`prepare_store` as ``centers_mm``), ``"bbox"`` (the record's
            bounding box) or ``"com"`` (depth centre of mass).
        num_points: points per frame stored (train at 256/512 and test at up to this many
            from the same store: any prefix of the stored points is a uniform sample).
        view_norm: apply view normalisation (False: the paper's ablation).
        sampling: ``"random"`` or ``"fps"``.
        seed: seed of the per-frame generators.
        min_points: frames whose crop holds fewer points are unusable (an empty or nearly
            empty crop means a wrong centre or no hand).
        subject_cube_mm: per-subject cube edges overriding ``cube_mm`` (NYU test subject 2:
            ``{"2": 250.0}``); given as a dict or pairs, stored as sorted pairs.
    """

    dataset: str
    split: str
    cube_mm: float
    depth_range_mm: tuple[float, float]
    center_source: str
    num_points: int = 2048
    view_norm: bool = True
    sampling: str = "random"
    seed: int = 0
    min_points: int = 50
    subject_cube_mm: tuple[tuple[str, float], ...] = field(default=())

    def __post_init__(self):
        def set_(name, value):
            object.__setattr__(self, name, value)

        # Normalise types so that equal configurations hash equally (300 vs 300.0).
        set_("cube_mm", float(self.cube_mm))
        set_("depth_range_mm", tuple(float(d) for d in self.depth_range_mm))
        set_("num_points", int(self.num_points))
        set_("seed", int(self.seed))
        set_("min_points", int(self.min_points))
        set_("view_norm", bool(self.view_norm))
        pairs = self.subject_cube_mm
        pairs = pairs.items() if isinstance(pairs, dict) else pairs
        set_("subject_cube_mm", tuple(sorted((str(s), float(c)) for s, c in pairs)))
        if self.center_source not in CENTER_SOURCES:
            raise HandbenchError(
                f"unknown centre source {self.center_source!r}; choose one of "
                + ", ".join(CENTER_SOURCES)
            )
        if self.sampling not in SAMPLING_METHODS:
            raise HandbenchError(
                f"unknown sampling {self.sampling!r}; choose one of " + ", ".join(SAMPLING_METHODS)
            )
        if self.num_points < 1 or self.min_points < 1:
            raise HandbenchError("num_points and min_points must be at least 1")
        near, far = self.depth_range_mm if len(self.depth_range_mm) == 2 else (0, -1)
        if not (0 <= near < far):
            raise HandbenchError(f"depth range {self.depth_range_mm} must be (near, far), near<far")
        if not self.cube_mm > 0 or any(not c > 0 for _, c in self.subject_cube_mm):
            raise HandbenchError("cube sizes must be positive (mm)")

    @classmethod
    def for_spec(cls, spec: CorpusSpec, split: str, **overrides) -> PrepareConfig:
        """The default configuration for ``spec``'s ``split`` (cube and depth range from spec).

        The centre source defaults to ``"gt"`` for ``train`` splits and ``"com"`` otherwise.
        """
        values = {
            "dataset": spec.name,
            "split": split,
            "cube_mm": spec.cube_mm,
            "depth_range_mm": spec.depth_range_mm,
            "center_source": "gt" if split.startswith("train") else "com",
        }
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

    def cube_for(self, subject: str) -> float:
        """The cube edge (mm) for frames of ``subject``."""
        return dict(self.subject_cube_mm).get(subject, self.cube_mm)

    def to_dict(self) -> dict:
        """A JSON-ready dict (tuples as lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> PrepareConfig:
        return cls(**d)

    def hash(self) -> str:
        """16 hex digits of the SHA-256 of the canonical JSON of :meth:`to_dict`."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


# --- one frame ----------------------------------------------------------------------------------


class FrameError(Exception):
    """A frame that cannot be prepared; ``str(exc)`` is the reason.

    Attributes:
        ref_center_mm: (3,) the reference centre, when one was found before the failure.
    """

    def __init__(self, reason: str, *, ref_center_mm: np.ndarray | None = None):
        super().__init__(reason)
        self.ref_center_mm = ref_center_mm


@dataclass
class PreparedFrame:
    """One frame's preprocessing result (see :func:`prepare_frame`).

    Attributes:
        points: (N, 3) float32, normalised frame.
        joints: (J, 3) float32 normalised frame, or None.
        rotation: (3, 3) float64 R; center_mm: (3,) float64 centroid c (camera mm).
        ref_center_mm: (3,) float64 the reference centre of the crop.
        center_source: the source used.
        num_cropped: points in the crop before sampling.
    """

    points: np.ndarray
    joints: np.ndarray | None
    rotation: np.ndarray
    center_mm: np.ndarray
    ref_center_mm: np.ndarray
    center_source: str
    num_cropped: int


def frame_rng(seed: int, frame_index: int) -> np.random.Generator:
    """The generator of frame ``frame_index`` (its position in the store).

    A Philox generator (counter-based: its streams are independent by construction) keyed by
    ``SeedSequence(seed)`` and started at the counter ``(0, 0, frame_index, 0)``: one stream
    per frame, so a store does not depend on the number of workers, the order chunks finish
    in, sharding or interruptions, and any frame can be prepared again on its own.
    """
    return _FrameRngs(seed)(frame_index)


class _FrameRngs:
    """The generators of :func:`frame_rng`, one Philox moved from frame to frame.

    The pipeline keeps one per chunk: building a bit generator per frame cost 60 us right after
    a PNG decode (caches cold). A generator it returns is valid until the next call; each call
    starts the frame's stream afresh (tested).
    """

    def __init__(self, seed: int):
        _check_rng_args(seed, 0)
        key = _philox_key(int(seed))
        self._bit_generator = np.random.Philox(key=key)
        self._generator = np.random.Generator(self._bit_generator)
        self._counter = np.zeros(4, np.uint64)
        self._state = {  # the setter copies it: one dict for every frame
            "bit_generator": "Philox",
            "state": {"counter": self._counter, "key": key},
            "buffer": np.zeros(4, np.uint64),
            "buffer_pos": 4,  # the buffer is empty: the next draw computes a block
            "has_uint32": 0,
            "uinteger": 0,
        }

    def __call__(self, frame_index: int) -> np.random.Generator:
        _check_rng_args(0, frame_index)
        self._counter[2] = int(frame_index)
        self._bit_generator.state = self._state
        return self._generator


def _check_rng_args(seed: int, frame_index: int) -> None:
    if not (0 <= int(seed) < 2**64 and 0 <= int(frame_index) < 2**64):
        raise ValueError("seed and frame index must be in [0, 2**64)")


@functools.lru_cache(maxsize=16)
def _philox_key(seed: int) -> np.ndarray:
    key = np.random.SeedSequence(seed).generate_state(2, np.uint64)
    key.setflags(write=False)
    return key


def reference_center(
    depth_mm: np.ndarray,
    camera: Intrinsics,
    config: PrepareConfig,
    *,
    joints_mm: np.ndarray | None = None,
    bbox_px=None,
    center_mm: np.ndarray | None = None,
    cube_mm: float | None = None,
) -> np.ndarray:
    """The crop centre (camera mm) from ``config.center_source``; raises FrameError if none."""
    source = config.center_source
    if source == "gt":
        if joints_mm is None:
            raise FrameError("no ground-truth joints for centre source 'gt'")
        centre = center_from_joints(joints_mm)
    elif source == "file":
        if center_mm is None:
            raise FrameError(INVALID_CENTER_REASON)
        centre = np.asarray(center_mm, dtype=np.float64)
    elif source == "bbox":
        if bbox_px is None:
            raise FrameError("no bounding box for centre source 'bbox'")
        centre = center_from_bbox(
            depth_mm, bbox_px, camera, config.depth_range_mm, cube_mm or config.cube_mm
        )
        if centre is None:
            raise FrameError(f"no depth in range {config.depth_range_mm} mm inside the box")
    else:
        centre = center_of_mass(depth_mm, camera, config.depth_range_mm)
        if centre is None:
            raise FrameError(f"no depth in range {config.depth_range_mm} mm for the centre of mass")
    if not math.isfinite(float(centre.sum())):  # any NaN or inf coordinate
        raise FrameError(f"the reference centre is not finite ({centre.tolist()})")
    return centre


def prepare_frame(
    depth_mm: np.ndarray,
    camera: Intrinsics,
    config: PrepareConfig,
    rng: np.random.Generator,
    *,
    joints_mm: np.ndarray | None = None,
    bbox_px=None,
    center_mm: np.ndarray | None = None,
    subject: str = "",
) -> PreparedFrame:
    """Preprocess one depth frame (also for live frames of your own camera).

    Args:
        depth_mm: (H, W) depth in mm, 0 = no data (uint16 and uint8 maps take the fast crop).
        camera: its intrinsics.
        config: the preprocessing configuration.
        rng: the frame's generator (see :func:`frame_rng`).
        joints_mm: (J, 3) ground truth in camera mm, or None.
        bbox_px: (x, y, w, h) for centre source ``"bbox"``.
        center_mm: (3,) reference centre for centre source ``"file"``.
        subject: selects ``config.subject_cube_mm``.

    Returns:
        A :class:`PreparedFrame` (the store holds the same values, up to float32 rounding).

    Raises:
        FrameError: no centre, or fewer than ``config.min_points`` points in the cube.
    """
    sampled, centroid, ref, num_cropped = crop_and_sample(
        depth_mm,
        camera,
        config,
        rng,
        joints_mm=joints_mm,
        bbox_px=bbox_px,
        center_mm=center_mm,
        subject=subject,
    )
    points, joints, rotation = normalise(sampled, joints_mm, centroid, view_norm=config.view_norm)
    return PreparedFrame(
        points=points,
        joints=joints,
        rotation=rotation,
        center_mm=centroid,
        ref_center_mm=ref,
        center_source=config.center_source,
        num_cropped=num_cropped,
    )


def crop_and_sample(
    depth_mm: np.ndarray,
    camera: Intrinsics,
    config: PrepareConfig,
    rng: np.random.Generator,
    *,
    joints_mm: np.ndarray | None = None,
    bbox_px=None,
    center_mm: np.ndarray | None = None,
    subject: str = "",
    ref_center_mm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The camera-frame half of :func:`prepare_frame`: centre, crop, centroid, sample.

    ``ref_center_mm``: the reference centre when the caller has found it already (from
    :func:`reference_center` with the same arguments), else None.

    Returns:
        ``(sampled (N, 3) float64 camera mm, centroid (3,) mm, reference centre (3,) mm,
        number of cropped points)``.

    Raises:
        FrameError: as :func:`prepare_frame` (carrying the reference centre when known).
    """
    cube = config.cube_for(subject)
    ref = ref_center_mm
    if ref is None:
        ref = reference_center(
            depth_mm,
            camera,
            config,
            joints_mm=joints_mm,
            bbox_px=bbox_px,
            center_mm=center_mm,
            cube_mm=cube,
        )
    if np.asarray(depth_mm).dtype in FAST_CROP_DTYPES:
        # The fast path: find the cube's pixels, back-project only the sampled ones.
        crop = crop_pixels(depth_mm, camera, ref, cube, config.depth_range_mm)
        num_cropped = len(crop)
        _check_count(num_cropped, cube, ref, config)
        centroid = crop.centroid()
        if config.sampling == "random":
            sampled = crop.points(random_indices(num_cropped, config.num_points, rng))
        else:
            all_points = crop.points()
            sampled = all_points[sample_indices(all_points, config.num_points, rng, "fps")]
    else:  # float, signed or 32-bit depth maps (e.g. a live camera's): the reference crop
        cropped = crop_cube(depth_mm, camera, ref, cube, config.depth_range_mm)
        num_cropped = len(cropped)
        _check_count(num_cropped, cube, ref, config)
        centroid = cropped.mean(axis=0)
        sampled = cropped[sample_indices(cropped, config.num_points, rng, config.sampling)]
    return sampled, centroid, ref, num_cropped


def _check_count(num_cropped: int, cube: float, ref: np.ndarray, config: PrepareConfig) -> None:
    if num_cropped < config.min_points:
        raise FrameError(
            f"only {num_cropped} depth points in the {cube:g} mm cube around the "
            f"{config.center_source} centre {np.round(ref, 1).tolist()} mm "
            f"(min_points={config.min_points})",
            ref_center_mm=ref,
        )


# --- one chunk (runs in a worker) ---------------------------------------------------------------


@dataclass(frozen=True)
class _Job:
    """What every chunk task shares (sent once to each worker)."""

    store: str
    load_depth: Callable[..., np.ndarray]
    camera: Intrinsics
    config: PrepareConfig
    num_joints: int
    on_error: str
    #: ``load_depth`` takes ``rows=`` (decodes only an image's first rows; see CorpusSpec).
    decodes_rows: bool


@dataclass(frozen=True)
class _ChunkResult:
    chunk: int
    frames: int
    #: (depth path, frame id, reason) of the frame that stopped the chunk (on_error="raise").
    error: tuple[str, str, str] | None = None


_WORKER_JOB: _Job | None = None
#: The store's arrays, opened once per worker process (each lookup reads metadata from disk).
_WORKER_ARRAYS: dict | None = None
#: Test hook: called as ``hook(chunk)`` after a chunk's arrays are written, before its done flag.
_AFTER_WRITE_HOOK: Callable[[int], None] | None = None


#: How often a worker checks that the prepare that started it is still there (seconds).
WATCH_PARENT_S = 0.5


def _init_worker(job: _Job, parent_pid: int) -> None:
    import cv2

    global _WORKER_JOB, _WORKER_ARRAYS
    _WORKER_JOB = job
    _WORKER_ARRAYS = None  # opened by the first chunk: a new store may not exist yet
    cv2.setNumThreads(1)  # see _opencv_single_threaded
    warm_heap()
    threading.Thread(target=_exit_without, args=(parent_pid, os.getppid()), daemon=True).start()


def _exit_without(parent_pid: int, ppid: int) -> None:
    """End this worker once the prepare that started it is gone (killed, even by SIGKILL).

    A pool worker otherwise waits for its next task forever: it holds both ends of the task
    queue's pipe, so it never sees end-of-file. The sign is the prepare exiting: a pidfd of it
    turns readable then (Linux 5.3+), also while it is a zombie its caller has not reaped yet
    (``kill(pid, 0)`` still succeeds on a zombie). Elsewhere the worker polls: its parent
    process changing, or the prepare no longer running. The chunk it was writing has no done
    flag, so the rerun redoes it.
    """
    try:
        pidfd = os.pidfd_open(parent_pid)
    except (AttributeError, OSError):  # not Linux 5.3+, or the prepare is already gone
        pidfd = None
    if pidfd is not None:
        select.select([pidfd], [], [])
        os._exit(1)
    while True:
        time.sleep(WATCH_PARENT_S)
        if os.getppid() != ppid or not _alive(parent_pid):
            os._exit(1)


#: Bytes :func:`warm_heap` allocates: more than a chunk's points (256 x 2048 x 3 float32) and
#: any decoded frame.
WARM_HEAP_BYTES = 8 << 20


def warm_heap() -> None:
    """Allocate and free one large buffer, so that decoded frames come from the heap at once.

    glibc hands out a large block with a fresh ``mmap`` and returns it on ``free``, until a
    freed block raises its threshold (glibc's dynamic rule) above the size asked for. A process
    that has only decoded frames maps and faults in 0.6 MB of new pages for each (measured:
    270 page faults, 0.25 ms per 640x480 frame, 7% of its decoding); prepare's first chunk
    buffers raise the threshold, but only once that chunk is done. Both prepare's workers and
    the benchmark's decode-only workers start with this (no effect on other allocators).
    """
    np.empty(WARM_HEAP_BYTES, np.uint8)  # mapped and unmapped at once, never touched


@contextlib.contextmanager
def _opencv_single_threaded():
    """One OpenCV thread while frames are prepared in this process, then the caller's setting.

    The crop's OpenCV kernels run on windows of ~10^5 pixels, for which OpenCV's thread pool
    costs more than it gains (measured on 640x480 frames: 300 us per crop and 460 us of CPU
    with the pool, 230 us of both on one thread), and it would take the other worker's core.
    """
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def _process_chunk(job, chunk, start, records, centers, arrays=None) -> _ChunkResult:
    """Prepare frames ``start .. start + len(records)`` and write them (one zarr chunk)."""
    global _WORKER_ARRAYS
    job = job or _WORKER_JOB
    if arrays is None:
        if _WORKER_ARRAYS is None:
            _WORKER_ARRAYS = st.open_frame_arrays(job.store)
        arrays = _WORKER_ARRAYS
    n, cfg = len(records), job.config
    p, j = cfg.num_points, job.num_joints
    out = {
        "points": np.full((n, p, 3), np.nan, np.float32),
        "joints": np.full((n, j, 3), np.nan, np.float32),
        "joints_mm": np.full((n, j, 3), np.nan, np.float32),
        "rotation": np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
        "center_mm": np.full((n, 3), np.nan),
        "ref_center_mm": np.full((n, 3), np.nan),
        "center_source": np.full(n, -1, np.int8),
        "num_cropped": np.zeros(n, np.int32),
        "valid": np.zeros(n, bool),
    }
    reasons = [""] * n
    source_code = CENTER_SOURCES.index(cfg.center_source)
    rngs = _FrameRngs(cfg.seed)
    box_rows = _BoxRows(job.camera.height)
    for k, (record, centre) in enumerate(zip(records, centers, strict=True)):
        if record.joints_mm is not None:
            out["joints_mm"][k] = record.joints_mm
        if centre is not None:
            out["ref_center_mm"][k] = out["center_mm"][k] = centre
        reason = record.error
        if reason:
            reasons[k] = reason
            continue
        if cfg.center_source == "file" and centre is None:
            reasons[k] = INVALID_CENTER_REASON  # the file's own verdict: never an error
            continue
        try:
            depth, ref = _load_for_crop(job, record, centre, box_rows)
            sampled, centroid, ref, count = crop_and_sample(
                depth,
                job.camera,
                cfg,
                rngs(start + k),
                joints_mm=record.joints_mm,
                bbox_px=record.bbox_px,
                center_mm=centre,
                subject=record.subject,
                ref_center_mm=ref,
            )
        except FrameError as exc:
            if job.on_error == "raise":
                return _ChunkResult(chunk, n, (str(record.depth_path), record.frame_id, str(exc)))
            reasons[k] = str(exc)
            if exc.ref_center_mm is not None:  # a fallback frame for predictions (identity R)
                out["ref_center_mm"][k] = out["center_mm"][k] = exc.ref_center_mm
            continue
        # Normalised frame by frame: the data stays in cache (a batched version is slower).
        points, joints, rotation = normalise(
            sampled, record.joints_mm, centroid, view_norm=cfg.view_norm
        )
        out["points"][k], out["rotation"][k] = points, rotation
        if joints is not None:
            out["joints"][k] = joints
        out["center_mm"][k], out["ref_center_mm"][k] = centroid, ref
        out["center_source"][k], out["num_cropped"][k], out["valid"][k] = source_code, count, True
    out["skip_reason"] = np.array(reasons, dtype=object)
    try:
        st.write_frames(arrays, start, out)
    except OSError as exc:  # disk full, permissions: the user's to fix, then resume
        raise write_error(job.store, exc) from None
    if _AFTER_WRITE_HOOK is not None:
        _AFTER_WRITE_HOOK(chunk)
    return _ChunkResult(chunk, n)


def _load_for_crop(job: _Job, record: FrameRecord, centre, box_rows: _BoxRows):
    """The depth map, decoded only down to the crop's last row where that can be known.

    Returns ``(depth, ref)``, ``ref`` the reference centre when it was found here (None:
    :func:`crop_and_sample` finds it). The crop reads no row below its pixel window, so any
    decoding that covers the window gives the same crop as the whole image (tested). A
    ground-truth or centre-file centre gives the window before decoding: three quarters of the
    rows on HANDS2017-like frames. A box's centre comes from the depths of the box, and its
    cube reaches below the box by an amount known only then: :class:`_BoxRows` guesses it from
    the chunk's earlier frames, and a frame it guessed short of is decoded again. The depth
    centre of mass needs the whole image.
    """
    cfg = job.config
    source = cfg.center_source
    if not job.decodes_rows or source == "com" or (source == "bbox" and record.bbox_px is None):
        return _load(job, record), None
    cube = cfg.cube_for(record.subject)
    cam = job.camera

    def last_row(ref: np.ndarray) -> int:
        return cube_pixel_box(ref, cube, cam, cfg.depth_range_mm)[3]

    if source != "bbox":  # gt, file: no depth needed for the centre
        ref = reference_center(None, cam, cfg, joints_mm=record.joints_mm, center_mm=centre)
        return _load(job, record, rows=last_row(ref)), ref
    box_last = bbox_pixel_box(record.bbox_px, cam.width, cam.height)[3]
    rows = box_rows.rows(box_last)
    depth = _load(job, record, rows=rows)
    ref = reference_center(depth, cam, cfg, bbox_px=record.bbox_px, cube_mm=cube)
    cube_last = last_row(ref)
    box_rows.seen(box_last, cube_last)
    if cube_last > rows:
        depth = _load(job, record, rows=cube_last)
    return depth, ref


#: :class:`_BoxRows`: frames decoded whole at the start of a chunk, and the quantile of the
#: overshoot below the box decoded after them.
BOX_ROWS_WARMUP = 16
BOX_ROWS_QUANTILE = 0.98


class _BoxRows:
    """The rows to decode for a box-centred frame, from the chunk's earlier frames.

    The cube around a box's centre reaches below the box by some rows (its "overshoot"; on the
    synthetic HANDS2017 test frames 73 at the median, 113 at the 90th percentile, never less
    than 0), known only once the centre is found. The first :data:`BOX_ROWS_WARMUP` frames of a
    chunk are decoded whole; each later one down to its box's last row plus the
    :data:`BOX_ROWS_QUANTILE` of the overshoots seen so far; a frame for which that is short is
    decoded a second time, down to its cube's last row. Measured on 1,024 synthetic HANDS2017
    test frames: 1.9% decoded twice, 94% of the rows of decoding every image whole in all. Only
    speed depends on it, never the store.
    """

    def __init__(self, height: int):
        self.height = height
        self.overshoots: list[int] = []  # sorted

    def rows(self, box_last: int) -> int:
        n = len(self.overshoots)
        if n < BOX_ROWS_WARMUP:
            return self.height
        margin = self.overshoots[min(n - 1, int(BOX_ROWS_QUANTILE * n))]
        return min(self.height, box_last + max(0, margin))

    def seen(self, box_last: int, cube_last: int) -> None:
        bisect.insort(self.overshoots, cube_last - box_last)


def _takes_rows(load_depth: Callable) -> bool:
    try:
        return "rows" in inspect.signature(load_depth).parameters
    except (TypeError, ValueError):  # no signature (a C function): the plain call only
        return False


def _load(job: _Job, record: FrameRecord, rows: int | None = None) -> np.ndarray:
    """Decode the depth image (``rows``: its first rows); every failure becomes a FrameError."""
    try:
        path = Path(record.depth_path)
        depth = job.load_depth(path) if rows is None else job.load_depth(path, rows=rows)
    except FileNotFoundError:
        raise FrameError("depth image not found") from None
    except InputFormatError as exc:
        # The reader names the file itself; keep only what is wrong.
        msg = str(exc)
        raise FrameError(msg.split(": ", 1)[1] if msg.startswith(exc.path) else msg) from None
    except Exception as exc:
        raise FrameError(f"cannot decode the depth image ({type(exc).__name__}: {exc})") from None
    depth = np.asarray(depth)
    shape = (job.camera.height, job.camera.width)
    if depth.shape != shape:
        raise FrameError(f"depth image is {depth.shape}, expected {shape} for this camera")
    return depth


# --- locks --------------------------------------------------------------------------------------


class StoreLock:
    """A non-blocking ``flock`` on a file next to an output (released when the process dies).

    Lock files sit beside the output (``.NAME.lock`` ...) rather than inside it, so that
    ``--overwrite`` can replace the output while holding the lock. Stores and model folders
    (``handbench train``, ``command="train"``) are locked this way.
    """

    def __init__(
        self, store: Path, suffix: str = "lock", *, shared: bool = False, command: str = "prepare"
    ):
        self.path = store.parent / f".{store.name}.{suffix}"
        self.store = store
        self.shared = shared
        self.command = command
        self._fh = None

    def acquire(self, *, blocking: bool = False) -> StoreLock:
        try:
            import fcntl
        except ImportError:  # not POSIX: no locking (documented)
            return self
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fh = open(self.path, "a+")  # noqa: SIM115 (held until release)
        except OSError as exc:  # a read-only or full folder: nothing can be written there
            raise write_error(self.path.parent, exc) from None
        mode = fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX
        try:
            fcntl.flock(fh.fileno(), mode | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            fh.seek(0)
            pid = fh.read().strip() or "?"
            fh.close()
            raise HandbenchError(
                f"another handbench {self.command} (pid {pid}) is writing {self.store}; wait for "
                "it to finish, or stop it and rerun this command to resume"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        self._fh = fh
        return self

    def release(self) -> None:
        if self._fh is not None:
            self._fh.close()  # closing the descriptor releases the flock
            self._fh = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


# --- the store ----------------------------------------------------------------------------------


def _raw_root(record: FrameRecord) -> Path | None:
    """The dataset root a record's ``depth_path`` lies under (``depth_path = root / frame_id``)."""
    path = Path(record.depth_path)
    parts = Path(record.frame_id).parts
    if path.parts[-len(parts) :] != parts:
        return None
    return Path(*path.parts[: -len(parts)]) if len(path.parts) > len(parts) else None


def _check_output(out: Path, records: Sequence[FrameRecord]) -> None:
    root = _raw_root(records[0])
    if root is not None:
        out_r, root_r = out.resolve(), root.resolve()
        if out_r == root_r or out_r.is_relative_to(root_r):
            raise HandbenchError(
                f"refusing to write the prepared store {out} inside the raw dataset tree {root}; "
                "choose an --out outside it"
            )
    if out.exists():
        if not out.is_dir():
            raise HandbenchError(f"{out} exists and is not a folder; choose another --out")
        if any(out.iterdir()) and not st.is_store(out):
            raise HandbenchError(
                f"{out} exists and is not a handbench store; choose another --out "
                "(handbench never deletes folders it did not create)"
            )


def _image_stats(records: Sequence[FrameRecord]) -> np.ndarray:
    """(F, 2) int64 size and modification time (ns) of each frame's depth image, -1 where it
    cannot be read: cheap, and it changes when an image is replaced."""
    out = np.full((len(records), 2), -1, np.int64)
    for k, record in enumerate(records):
        with contextlib.suppress(OSError, ValueError):
            info = os.stat(record.depth_path)
            out[k] = info.st_size, info.st_mtime_ns
    return out


def _inputs_hash(records, centers, spec: CorpusSpec) -> str:
    """SHA-256 (16 hex) of everything the records and centres contribute to the store."""
    h = hashlib.sha256()
    h.update(spec.layout.name.encode())
    for record, centre in zip(records, centers, strict=True):
        h.update(f"{record.frame_id}\0{record.subject}\0{record.error}\0".encode())
        h.update(repr(record.bbox_px).encode())
        if record.joints_mm is not None:
            h.update(np.ascontiguousarray(record.joints_mm, dtype=np.float32).tobytes())
        if centre is not None:
            h.update(np.asarray(centre, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def _not_utf8(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return True
    return False


def _validate_records(records, spec: CorpusSpec, config: PrepareConfig, centers_mm) -> list:
    """Check the inputs before anything is written; returns each frame's reference centre."""
    if not records:
        raise HandbenchError(f"no frames to prepare for {config.dataset} {config.split}")
    seen: set[str] = set()
    for record in records:
        if _not_utf8(f"{record.frame_id}{record.subject}"):
            # A name the file system holds as bytes (os.fsdecode's surrogates): a store keeps
            # ids as UTF-8 text.
            raise HandbenchError(
                f"the raw file name {str(record.depth_path)!a} is not UTF-8 text; rename it "
                "(e.g. with convmv from its encoding) and rerun"
            )
        if record.frame_id in seen:
            raise HandbenchError(
                f"frame {record.frame_id} is listed twice ({record.source or record.depth_path}); "
                "frame ids must be unique"
            )
        seen.add(record.frame_id)
    num_joints = spec.layout.num_joints
    usable = [r for r in records if not r.error]
    for record in usable:
        if record.joints_mm is not None and np.shape(record.joints_mm) != (num_joints, 3):
            raise InputFormatError(
                record.source or record.depth_path,
                f"{np.shape(record.joints_mm)} joints, expected ({num_joints}, 3) "
                f"({spec.layout.name})",
                frame=record.frame_id,
            )
    source = config.center_source
    if source == "gt":
        missing = [r.frame_id for r in usable if r.joints_mm is None]
        if missing:
            raise HandbenchError(
                f"centre source 'gt' needs ground truth, but {len(missing)} frames have none "
                f"(first: {missing[0]}); use a centre file (--centers) or the 'com' source"
            )
    if source == "bbox":
        missing = [r.frame_id for r in usable if r.bbox_px is None]
        if missing:
            raise HandbenchError(
                f"centre source 'bbox' needs a bounding box per frame; {len(missing)} have none "
                f"(first: {missing[0]})"
            )
    if source == "file":
        if centers_mm is None:
            raise HandbenchError("centre source 'file' needs a centre file (--centers FILE)")
        missing = [r.frame_id for r in usable if r.frame_id not in centers_mm]
        if missing:
            raise HandbenchError(
                f"the centre file has no centre for {len(missing)} frames (first: {missing[0]}); "
                "is it the file of this split?"
            )
    if centers_mm is not None and source != "file":
        raise HandbenchError(f"centres were given but the centre source is {source!r}, not 'file'")
    if source == "file":
        return [
            None if centers_mm.get(r.frame_id) is None else np.asarray(centers_mm[r.frame_id])
            for r in records
        ]
    return [None] * len(records)


def _store_attrs(records, spec, config, inputs_hash) -> dict:
    cam = spec.camera
    return {
        "handbench_store": st.STORE_FORMAT,
        "version": __version__,
        "sampler": SAMPLER,
        "dataset": config.dataset,
        "split": config.split,
        "layout": spec.layout.name,
        "num_frames": len(records),
        "num_points": config.num_points,
        "num_joints": spec.layout.num_joints,
        "has_joints": all(r.joints_mm is not None for r in records),
        "camera": dataclasses.asdict(cam),
        "norm_scale_mm": NORM_SCALE_MM,
        "config": config.to_dict(),
        "config_hash": config.hash(),
        "inputs_hash": inputs_hash,
        "center_source_names": list(CENTER_SOURCES),
    }


def default_chunk_frames() -> int:
    """Frames per chunk of a new store: ``$HANDBENCH_CHUNK_FRAMES``, else 256.

    Smaller chunks make resumes lose less work (and let tests interrupt a run between chunks
    with few frames); larger ones mean fewer files.
    """
    text = os.environ.get("HANDBENCH_CHUNK_FRAMES", "").strip()
    if not text:
        return st.DEFAULT_CHUNK_FRAMES
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise HandbenchError(
            f"HANDBENCH_CHUNK_FRAMES={text!r} must be a positive number of frames (e.g. 256)"
        )
    return value


def _differences(stored: dict, config: PrepareConfig) -> str:
    new = config.to_dict()
    diffs = [f"{k}: {stored.get(k)!r} -> {new[k]!r}" for k in new if stored.get(k) != new[k]]
    return ", ".join(diffs) or "same options, other handbench version"


def _check_existing(
    out: Path,
    attrs: dict,
    config: PrepareConfig,
    inputs_hash: str,
    image_stats: np.ndarray,
    remedy: str,
) -> None:
    """An existing store must be whole and match the requested configuration and inputs, the
    depth image files included; ``remedy`` is what the messages tell the user to do."""
    damage = st.damage(out)
    if damage:
        raise HandbenchError(f"{out}: the store is damaged ({damage}); {remedy}")
    if attrs.get("config_hash") != config.hash():
        raise HandbenchError(
            f"{out} was prepared with a different configuration "
            f"({_differences(attrs.get('config', {}), config)}); {remedy}, or choose another "
            "--out"
        )
    if attrs.get("inputs_hash") != inputs_hash:
        raise HandbenchError(
            f"{out} was prepared from different input frames (annotations, frame list or "
            f"centres changed); {remedy}, or choose another --out"
        )
    changed = st.changed_images(out, image_stats)
    if changed is not None:
        raise HandbenchError(
            f"{out}: the depth image of frame {quote(changed)} changed (size or modification "
            f"time) since the store was {'prepared' if attrs.get('complete') else 'started'}; "
            f"{remedy}"
        )
    if attrs.get("complete"):
        return
    if attrs.get("version") != __version__:
        raise HandbenchError(
            f"{out} was started by handbench {attrs.get('version')}, this is {__version__}; "
            f"{remedy} with this version"
        )
    if attrs.get("sampler") != SAMPLER:
        raise HandbenchError(
            f"{out} was started by an earlier handbench that sampled points with another "
            f"generator; {remedy} with this version"
        )


def _staging(out: Path) -> Path:
    """Where ``--overwrite`` builds the successor of the store ``out`` (the rerun of an
    interrupted ``--overwrite`` resumes it there)."""
    return out.parent / f".{out.name}.overwrite"


def _swap_in(staging: Path, out: Path) -> Path:
    """Put the complete store ``staging`` in the place of ``out`` in one step, then delete the
    old store (first moved to a name no run reads, so a kill while deleting leaves no half
    store under a name a rerun trusts). Returns ``out``.

    Refused while another command reads ``out`` (see :func:`handbench.storage.store.reader_lock`:
    a training would go on with other data); the rerun finds the new store complete and swaps.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: no locking (documented)
        fcntl = None
    readers = None
    if fcntl is not None:
        readers = open(st.readers_file(out), "a+")  # noqa: SIM115 (closed below)
        try:
            fcntl.flock(readers.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            readers.close()
            raise HandbenchError(
                f"{out} is being read by another handbench command (train, predict, evaluate, "
                f"info ...); its successor is complete in {staging.name} beside it: rerun this "
                "command once that one has finished, to put it in place"
            ) from None
    try:
        exchange_paths(staging, out)
    finally:
        if readers is not None:
            readers.close()
    doomed = out.parent / f".{out.name}.removing-{os.getpid()}"
    os.rename(staging, doomed)
    shutil.rmtree(doomed, ignore_errors=True)
    return out


def _create_atomically(out: Path, **create_args) -> dict:
    """Create the (incomplete) store under a temporary name, then rename it into place.

    A run killed while creating leaves only the temporary folder (removed by the next run), never
    a half-made store. Shard runs starting together race on the rename: the first wins and the
    others open its store (returning its attributes, checked by the caller like any existing
    store).
    """
    for stale in out.parent.glob(f".{out.name}.creating-*"):
        pid = stale.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)
    tmp = out.parent / f".{out.name}.creating-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        st.create_store(tmp, **create_args)
    except OSError as exc:  # disk full, read-only: nothing is left behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise write_error(out, exc) from None
    try:
        os.rename(tmp, out)  # atomic; replaces an empty folder, fails on a non-empty one
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        attrs = st.read_store_attrs(out)
        if attrs is None:
            raise HandbenchError(
                f"{out} appeared while creating the store and is not a handbench store; "
                "choose another --out"
            ) from None
        return attrs
    return st.read_store_attrs(out)


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, exited but not reaped, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    try:  # Linux: the state after the command name in /proc/PID/stat; Z is a zombie
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _chunks_of_shard(num_chunks: int, shard: tuple[int, int] | None) -> np.ndarray:
    if shard is None:
        return np.arange(num_chunks)
    i, n = shard
    return np.array_split(np.arange(num_chunks), n)[i]


def _say(progress: bool, message: str) -> None:
    if progress:
        print(message, file=sys.stderr, flush=True)


def _pool_context():
    # forkserver/spawn, not fork: zarr runs an asyncio thread and forking a threaded process is
    # unsafe. forkserver starts workers fast (they fork from a clean server process).
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        # Imported once, not per worker (Pillow: the PNG rows decoder's, 14 ms).
        ctx.set_forkserver_preload(["handbench.pipeline", "PIL.PngImagePlugin"])
        return ctx
    return multiprocessing.get_context("spawn")


def prepare_store(
    records: Sequence[FrameRecord],
    spec: CorpusSpec,
    out: str | Path,
    config: PrepareConfig,
    *,
    centers_mm: dict[str, np.ndarray | None] | None = None,
    workers: int = 1,
    shard: tuple[int, int] | None = None,
    overwrite: bool = False,
    on_error: str = "raise",
    progress: bool = True,
    chunk_frames: int | None = None,
) -> Path:
    """Prepare ``records`` into the store ``out`` (see the module notes for the semantics).

    Args:
        records: the split's frames in their order (a reader's output). Records carrying an
            a non-empty ``error`` are stored as skipped with that reason.
        spec: the corpus (camera, layout, ``load_depth``).
        out: the store folder.
        config: the preprocessing configuration.
        centers_mm: frame id -> (3,) reference centre in canonical camera mm or None
            (``invalid``), for ``config.center_source == "file"``
            (:func:`handbench.preprocess.read_centers`).
        workers: worker processes (1: in this process).
        shard: ``(i, n)``: prepare only the i-th of n slices; run :func:`finalize_store` after
            all n finished.
        overwrite: replace an existing store (not with ``shard``).
        on_error: ``"raise"`` or ``"skip"`` for frames that cannot be prepared.
        progress: show a progress bar and messages on stderr.
        chunk_frames: frames per zarr chunk (a new store only; an existing one keeps its own).

    Returns:
        ``out`` as a Path.
    """
    out = Path(out).expanduser()
    records = list(records)
    if chunk_frames is None:
        chunk_frames = default_chunk_frames()
    if int(chunk_frames) < 1:
        raise HandbenchError(f"chunk_frames must be at least 1, not {chunk_frames!r}")
    chunk_frames = int(chunk_frames)
    if on_error not in ON_ERROR:
        raise HandbenchError(f"on_error must be 'raise' or 'skip', not {on_error!r}")
    if workers < 1:
        raise HandbenchError("workers must be at least 1")
    if config.dataset != spec.name:
        raise HandbenchError(f"config is for {config.dataset!r} but the corpus is {spec.name!r}")
    if shard is not None:
        i, n = (int(x) for x in shard)
        if not (n >= 1 and 0 <= i < n):
            raise HandbenchError(f"shard must be (i, n) with 0 <= i < n, got {shard!r}")
        shard = (i, n)
        if overwrite:
            raise HandbenchError(
                "--overwrite cannot be combined with shards (they share one store): delete "
                f"{out} once before starting the shards"
            )
    centers = _validate_records(records, spec, config, centers_mm)
    _check_output(out, records)
    inputs_hash = _inputs_hash(records, centers, spec)
    image_stats = _image_stats(records)
    remedy = (
        "rerun with --overwrite to replace it"
        if shard is None
        else f"delete {out} once, then start the shards again"  # --overwrite is refused
    )
    job = _Job(
        str(out),
        spec.load_depth,
        spec.camera,
        config,
        spec.layout.num_joints,
        on_error,
        _takes_rows(spec.load_depth),
    )
    if workers > 1:
        _check_picklable(job)

    if shard is None:
        main = StoreLock(out).acquire()
        locks = [main]
    else:
        main = StoreLock(out, shared=True).acquire()
        locks = [main, StoreLock(out, f"shard-{shard[0]}-of-{shard[1]}.lock").acquire()]
    stack = contextlib.ExitStack()
    try:
        for stale in out.parent.glob(f".{out.name}.removing-*"):
            shutil.rmtree(stale, ignore_errors=True)  # an old store a killed _swap_in deleted
        attrs = st.read_store_attrs(out)
        target = out
        if attrs is not None and overwrite:
            # The old store stays whole until its successor is complete (_swap_in).
            target = _staging(out)
            _say(progress, f"overwriting {out} (building {target.name} beside it)")
            attrs = st.read_store_attrs(target)
            try:
                if attrs is not None:
                    _check_existing(target, attrs, config, inputs_hash, image_stats, remedy)
            except HandbenchError:  # an earlier --overwrite with other options: start again
                attrs = None
            if attrs is None:
                shutil.rmtree(target, ignore_errors=True)
            job = dataclasses.replace(job, store=str(target))
        pool = None
        if attrs is None:
            # A new store: its worker processes start (fork, import, initialise) while it is
            # created, instead of after (measured: the first chunks start about 20 ms sooner).
            new_chunks = len(_chunks_of_shard(-(-len(records) // chunk_frames), shard))
            if workers > 1 and new_chunks > 1:
                pool = stack.enter_context(_start_pool(job, min(workers, new_chunks)))
            attrs = _create_atomically(
                target,
                frame_ids=[r.frame_id for r in records],
                subjects=[r.subject for r in records],
                image_stats=image_stats,
                num_points=config.num_points,
                num_joints=spec.layout.num_joints,
                attrs=_store_attrs(records, spec, config, inputs_hash),
                chunk_frames=chunk_frames,
            )
        _check_existing(target, attrs, config, inputs_hash, image_stats, remedy)
        if attrs.get("complete"):
            if target != out:
                return _swap_in(target, out)
            _say(progress, f"already prepared: {out} (use --overwrite to redo it)")
            return out
        group = st._open_group(target, mode="r+")
        chunk = int(group.attrs["chunk_frames"])
        num_chunks = -(-len(records) // chunk)
        mine = _chunks_of_shard(num_chunks, shard)
        done = st.done_chunks(group)
        todo = [int(c) for c in mine if not done[c]]
        total = sum(min(chunk, len(records) - c * chunk) for c in mine)
        remaining = sum(min(chunk, len(records) - c * chunk) for c in todo)
        if pool is None and workers > 1 and len(todo) > 1:
            pool = stack.enter_context(_start_pool(job, min(workers, len(todo))))
        with stack:
            _run_chunks(
                job, group, records, centers, todo, chunk, workers, progress, total, remaining, pool
            )
        if shard is None:
            _finalize(target, group)
            return out if target == out else _swap_in(target, out)
        _say(
            progress,
            f"shard {shard[0]}/{shard[1]} of {out} done; finalise once every shard has finished",
        )
        return out
    finally:
        stack.close()  # the pool, when an error came before the chunks ran
        for lock in reversed(locks):
            lock.release()


def _start_pool(job: _Job, workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` processes, started now: each starts on a task while none is idle."""
    pool = ProcessPoolExecutor(
        workers, mp_context=_pool_context(), initializer=_init_worker, initargs=(job, os.getpid())
    )
    for _ in range(workers):
        pool.submit(int)
    return pool


def _run_chunks(
    job, group, records, centers, todo, chunk, workers, progress, total, remaining, pool
):
    """Process chunks ``todo`` in ``pool`` (:func:`_start_pool`, shut down by the caller) or, if
    None, in this process; mark each done after it is written."""
    from handbench.core.progress import progress_bar

    def task(c):
        lo, hi = c * chunk, min((c + 1) * chunk, len(records))
        return c, lo, records[lo:hi], centers[lo:hi]

    bar = progress_bar(
        total=total,
        initial=total - remaining,
        unit="frame",
        desc=f"{job.config.dataset} {job.config.split}",
        disable=not progress,
    )

    errors: list[_ChunkResult] = []

    def finish(result: _ChunkResult):
        if result.error is not None:
            errors.append(result)
            return
        try:
            st.mark_done(group, result.chunk)
        except OSError as exc:  # the chunk is written but not marked: the rerun redoes it
            raise write_error(job.store, exc) from None
        bar.update(result.frames)

    try:
        if pool is None:
            arrays = st.open_frame_arrays(job.store)
            warm_heap()
            with _opencv_single_threaded():
                for c in todo:
                    finish(_process_chunk(job, *task(c), arrays=arrays))
                    if errors:
                        break
        else:
            pending = set()
            queue = list(reversed(todo))
            try:
                while queue or pending:
                    # After an error, submit nothing more but let earlier chunks finish, so
                    # the error reported is the first in frame order, as with one worker.
                    while queue and not errors and len(pending) < 2 * workers:
                        pending.add(pool.submit(_process_chunk, None, *task(queue.pop())))
                    if not pending:
                        break
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        finish(fut.result())
            except BaseException:
                for fut in pending:
                    fut.cancel()
                raise
    finally:
        bar.close()
    if errors:
        path, frame_id, reason = min(errors, key=lambda r: r.chunk).error
        raise InputFormatError(
            path, f"{reason}; fix the file or rerun with --on-error skip", frame=frame_id
        )


def _check_picklable(job: _Job) -> None:
    """Workers receive the job by pickling: fail early, with the fix, if it cannot be."""
    import pickle

    try:
        pickle.dumps(job)
    except Exception as exc:
        raise HandbenchError(
            f"cannot send the corpus's load_depth to worker processes ({exc}); it must be a "
            "module-level function, or use --workers 1"
        ) from None


def _finalize(out: Path, group) -> Path:
    """Check every frame is present exactly once and mark the store complete."""
    attrs = dict(group.attrs)
    num_frames, chunk = int(attrs["num_frames"]), int(attrs["chunk_frames"])
    done = st.done_chunks(group)
    if not done.all():
        missing = np.flatnonzero(~done)
        frame_ids = group["frame_id"]
        first = [str(frame_ids[int(c) * chunk]) for c in missing[:3]]
        ranges = ", ".join(
            f"{int(c) * chunk}-{min((int(c) + 1) * chunk, num_frames) - 1}" for c in missing[:5]
        )
        count = sum(min(chunk, num_frames - int(c) * chunk) for c in missing)
        raise HandbenchError(
            f"{out}: {count} frames are missing ({len(missing)} of {len(done)} chunks, frame "
            f"indices {ranges}{' ...' if len(missing) > 5 else ''}; first ids: "
            f"{', '.join(first)}); run the shards that hold them, then finalise again"
        )
    valid = np.asarray(group["valid"][:], dtype=bool)
    reasons = np.asarray(group["skip_reason"][:]).tolist()
    has_reason = np.array([r != "" for r in reasons], dtype=bool)
    both_or_none = np.flatnonzero(valid == has_reason)
    if both_or_none.size:
        k = int(both_or_none[0])
        raise HandbenchError(
            f"{out}: frame {group['frame_id'][k]} is neither prepared nor skipped (the store is "
            "damaged); rerun prepare with --overwrite"
        )
    frame_ids = np.asarray(group["frame_id"][:]).tolist()
    if len(set(frame_ids)) != num_frames:
        raise HandbenchError(f"{out}: frame ids are not unique (damaged store); use --overwrite")
    skipped = [
        {"frame_id": str(frame_ids[k]), "reason": str(reasons[k])} for k in np.flatnonzero(~valid)
    ]
    group.update_attributes(
        {
            "complete": True,
            "num_valid": int(valid.sum()),
            "num_skipped": len(skipped),
            "skipped": skipped,
        }
    )
    return out


def finalize_store(out: str | Path) -> Path:
    """Finish a store prepared in shards: check every frame is present once, mark it complete.

    Raises:
        HandbenchError: chunks missing (naming the frames), a run still writing, not a store.
    """
    out = Path(out).expanduser()
    attrs = st.read_store_attrs(out)
    if attrs is None:
        raise HandbenchError(f"{out}: not a handbench prepared store")
    with StoreLock(out).acquire():
        group = st._open_group(out, mode="r+")
        if group.attrs.get("complete"):
            return out
        return _finalize(out, group)


__all__ = [
    "FrameError",
    "PrepareConfig",
    "PreparedFrame",
    "StoreLock",
    "finalize_store",
    "frame_rng",
    "prepare_frame",
    "prepare_store",
    "reference_center",
]
