"""Result and ground-truth files: lenient, fast, exact-error readers and atomic writers.

Formats (``fmt`` names, also the ``--format`` choices of ``handbench evaluate``):

``uvd`` (alias ``community``)
    The community results format of xinghaochen/awesome-hand-pose-estimation: one frame per
    line, ``J*3`` numbers ``u1 v1 d1 u2 v2 d2 ...`` (pixels, pixels, mm), no name column, line
    order = the dataset's test list (NYU: 14 joints, ICVL: 16, MSRA: 21)::

        169.221 199.638 736.417 174.367 231.459 753.061 ... 210.217 268.604 778.299

    Converted to camera mm with the dataset's intrinsics (:data:`handbench.core.camera.CAMERAS`).
``xyz``
    The same layout with camera ``x y z`` in mm in the dataset's own convention (NYU: y up as in
    ``joint_data.mat``; the others y down). A file with a frame name column or a handbench header
    given ``--format xyz`` is read as ``hands2017`` / ``handbench`` (both are xyz).
``hands2017``
    HANDS2017 ``result.txt`` / annotation lines: a frame name, then ``J*3`` camera xyz in mm
    (y down), any whitespace between fields::

        frame\\images\\image_D00000001.png<TAB>-52.1740<TAB>18.4770<TAB>391.0330<TAB>...

    Names are normalised to handbench frame ids: backslashes become ``/`` and a bare
    ``image_D00000001.png`` becomes ``frame/images/image_D00000001.png`` (the test set).
``handbench``
    handbench's own prediction file, written by :func:`write_predictions`::

        # handbench-predictions v1 dataset=nyu layout=nyu36 units=mm frame=camera-canonical-y-down
        test/depth_1_0000001.png<TAB>-56.1234 -12.5000 736.4170 ...

    The frame id runs up to the first TAB (ids may hold spaces: ``Subject_1/1 75/...``); the
    numbers are in the canonical camera frame (mm, x right, y down, z forward).
``npy``
    A NumPy ``.npy`` array ``(F, J, 3)`` (or ``(F, J*3)``) of canonical camera xyz in mm,
    matched to the ground truth by order.
``zip``
    A HANDS2017 submission zip; its root ``result.txt`` is read as ``hands2017`` lines.

Parsing is lenient about whitespace (spaces, tabs, CRLF, trailing separators, blank lines,
``#`` comment lines) and strict about content: a wrong count of numbers, a token that is not a
number, NaN or inf is an :class:`~handbench.errors.InputFormatError` naming the file, the line
and what was expected. Large files are parsed in blocks with NumPy's C tokenizer; a block it
cannot take as-is is re-read line by line (:func:`_parse_block_slow`, the reference semantics),
which finds the offending line.
"""

from __future__ import annotations

import contextlib
import io
import re
import urllib.parse
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handbench.core.atomic import NotRegularFile, atomic_write_text, open_regular, read_regular
from handbench.core.camera import (
    CAMERAS,
    MAX_ABS_COORDINATE,
    native_to_canonical,
    uvd_to_xyz,
    xyz_to_uvd,
)
from handbench.core.joints import DATASET_EVAL_LAYOUT, DATASET_LAYOUT, convert_joints, get_layout
from handbench.datasets import hands2017
from handbench.errors import HandbenchError, InputFormatError, quote
from handbench.evaluation.metrics import as_str_array

#: Format names accepted by :func:`read_joints` (``auto`` detects one of the others).
FORMATS: tuple[str, ...] = (
    "auto",
    "uvd",
    "community",
    "xyz",
    "hands2017",
    "handbench",
    "npy",
    "zip",
)

#: First line of a handbench prediction file, followed by ``key=value`` fields.
HANDBENCH_MAGIC = "# handbench-predictions"
HANDBENCH_VERSION = "v1"
#: The coordinate frame handbench files are written in (see :mod:`handbench.core.camera`).
HANDBENCH_FRAME = "camera-canonical-y-down"
#: Decimals of the numbers handbench writes (0.1 um: far below any error of interest).
HANDBENCH_DECIMALS = 4
#: Decimals of community (uvd) files, as the published result files use.
COMMUNITY_DECIMALS = 3

#: NYU's test set: Kinect 1 frames ``test/depth_1_0000001.png`` ... ``test/depth_1_0008252.png``.
NYU_TEST_FRAMES = 8252
#: Folder of HANDS2017 test frames; bare ``image_D%08d.png`` names are taken to live there.
HANDS2017_TEST_DIR = hands2017.frame_id("test", "").rstrip("/")

#: The UTF-8 byte-order mark some editors put at the start of a text file.
UTF8_BOM = b"\xef\xbb\xbf"
#: Blocks of about this many bytes are parsed at once (cut at line ends).
BLOCK_BYTES = 8 << 20

_NYU_TEST_ID = re.compile(r"test/depth_1_(\d{7})\.png")


# --------------------------------------------------------------------------------------------
# Low-level table parsing
# --------------------------------------------------------------------------------------------
@dataclass
class Table:
    """Rows of a line-based numeric file.

    Attributes:
        names: (R,) first field of each row (the frame name) or None for number-only files.
        values: (R, K) float64 numbers of each row, all finite.
        lines: (R,) int64 1-based line number of each row in the file.
    """

    names: list[str] | None
    values: np.ndarray
    lines: np.ndarray


@dataclass
class _Expect:
    """What each row must hold; ``ncols`` is fixed by the first row when not given."""

    ncols: int | None
    allowed_joints: tuple[int, ...] | None
    coords: str  # "u v d" or "x y z", for messages
    name_column: str | None  # None, "ws" (name ends at whitespace), "tab" (ends at first TAB)
    what: str | None = None  # a description of the numbers that replaces the joint wording

    def describe(self, ncols: int | None = None) -> str:
        ncols = ncols or self.ncols
        lead = "a frame name, then " if self.name_column else ""
        if self.what:
            return lead + self.what
        if ncols:
            return f"{lead}{ncols} numbers ({ncols // 3} joints x {self.coords})"
        if self.allowed_joints:
            counts = " or ".join(str(3 * j) for j in self.allowed_joints)
            joints = " or ".join(str(j) for j in self.allowed_joints)
            return f"{lead}{counts} numbers ({joints} joints x {self.coords})"
        return f"{lead}3 numbers ({self.coords}) per joint"

    def accepts(self, ncols: int) -> bool:
        if self.ncols is not None:
            return ncols == self.ncols
        if ncols == 0 or ncols % 3:
            return False
        return self.allowed_joints is None or ncols // 3 in self.allowed_joints


def parse_table(
    data: bytes,
    path,
    *,
    name_column: str | None = None,
    ncols: int | None = None,
    allowed_joints: tuple[int, ...] | None = None,
    coords: str = "x y z",
    start: int = 0,
    first_line: int = 1,
    what: str | None = None,
) -> Table:
    """Parse the rows of a line-based numeric file.

    Blank lines and lines starting with ``#`` are skipped; fields are separated by any
    whitespace (with ``name_column="tab"`` the name ends at the first TAB and may hold spaces).

    Args:
        data: the file's bytes.
        path: the file, for messages.
        name_column: None (numbers only), ``"ws"`` or ``"tab"`` (see above).
        ncols: numbers per row; None to take it from the first row.
        allowed_joints: with ``ncols=None``, the joint counts (ncols / 3) that are accepted.
        coords: what each triple is (``"u v d"``, ``"x y z"``), for messages.
        start: byte offset where rows begin (after a header).
        first_line: 1-based line number of the line at ``start``.
        what: how messages describe a row's numbers (default: in joints x ``coords``).

    Returns:
        The :class:`Table` (possibly with zero rows).

    Raises:
        InputFormatError: naming the first offending line.
    """
    expect = _Expect(ncols, allowed_joints, coords, name_column, what)
    names: list[str] | None = [] if name_column else None
    # Cut the data into blocks at line ends first, counting lines once; rows then go straight
    # into one array sized for every line (trimmed at the end), so a large file is not held
    # twice while blocks are concatenated.
    bounds, pos, size = [], start, len(data)
    while pos < size:
        end = size if pos + BLOCK_BYTES >= size else data.find(b"\n", pos + BLOCK_BYTES)
        end = size if end == -1 else end + 1
        bounds.append((pos, end, data.count(b"\n", pos, end)))
        pos = end
    out: np.ndarray | None = None
    lines = np.empty(sum(b[2] for b in bounds) + 1, dtype=np.int64)
    rows, line_no = 0, first_line
    for pos, end, newlines in bounds:
        block = data[pos:end]
        result = None
        # The fast path handles plain ASCII without comments; anything else (and any block it
        # cannot take as-is) is re-read line by line, which also yields the exact error.
        if block.isascii() and b"#" not in block:
            nlines = newlines + (0 if block.endswith(b"\n") else 1)
            result = _parse_block_fast(block, expect, line_no, nlines)
        if result is None:
            result = _parse_block_slow(block, path, expect, line_no)
        block_names, values, block_lines = result
        if expect.ncols is None and values.shape[0]:
            expect.ncols = values.shape[1]
        if values.shape[0]:
            if out is None:
                out = np.empty((len(lines), values.shape[1]), dtype=np.float64)
            out[rows : rows + len(values)] = values
            lines[rows : rows + len(values)] = block_lines
            rows += len(values)
        if names is not None:
            names.extend(block_names)
        line_no += newlines
    if out is None:
        out = np.empty((0, expect.ncols or 0), dtype=np.float64)
    return Table(names, out[:rows], lines[:rows])


def _parse_block_fast(block: bytes, expect: _Expect, line_no: int, nlines: int):
    """NumPy's C tokenizer on a block of ASCII lines; None when the block needs the slow path."""
    text = block.decode("ascii")
    names = None
    if expect.name_column:
        lines = text.split("\n")
        if lines[-1] == "":
            lines.pop()
        sep = None if expect.name_column == "ws" else "\t"
        try:
            parts = [ln.split(sep, 1) for ln in lines]
            bodies = [p[1] for p in parts]
        except IndexError:  # a blank line, or a name without numbers
            return None
        names = [p[0] for p in parts]
        if sep == "\t":
            names = [n.strip() for n in names]
            if not all(names):
                return None
        text = "\n".join(bodies)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            values = np.loadtxt(io.StringIO(text), dtype=np.float64, comments=None, ndmin=2)
    except Exception:  # any refusal: the slow path says what is wrong, or reads it correctly
        return None
    if values.shape[0] != nlines or not expect.accepts(values.shape[1]):
        return None  # blank lines shifted the rows, or a wrong count: find the line slowly
    if not (np.abs(values) <= MAX_ABS_COORDINATE).all():  # also NaN and inf
        return None
    return names, values, np.arange(line_no, line_no + nlines, dtype=np.int64)


def _parse_block_slow(block: bytes, path, expect: _Expect, line_no: int):
    """The reference semantics, line by line; raises on the first offending line."""
    try:
        text = block.decode("utf-8")
    except UnicodeDecodeError as exc:
        bad_line = line_no + block.count(b"\n", 0, exc.start)
        raise InputFormatError(
            path,
            f"is not UTF-8 text (byte 0x{block[exc.start]:02x}); expected a text file",
            line=bad_line,
        ) from None
    raw_lines = text.split("\n")
    if raw_lines and raw_lines[-1] == "":
        raw_lines.pop()
    names: list[str] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    for offset, raw in enumerate(raw_lines):
        number = line_no + offset
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if expect.name_column == "tab":
            if "\t" not in raw:
                raise InputFormatError(
                    path,
                    f"expected {expect.describe()}, with a TAB after the frame id; found no TAB",
                    line=number,
                )
            name, rest = raw.split("\t", 1)
            name = name.strip()
            if not name:
                raise InputFormatError(
                    path, "the frame id before the first TAB is empty", line=number
                )
            tokens = rest.split()
        elif expect.name_column == "ws":
            tokens = stripped.split()
            name = tokens.pop(0)
        else:
            tokens = stripped.split()
            name = None
        if expect.ncols is None:
            if not expect.accepts(len(tokens)):
                raise InputFormatError(
                    path, f"expected {expect.describe()}, found {len(tokens)} numbers", line=number
                )
            expect.ncols = len(tokens)
        elif len(tokens) != expect.ncols:
            raise InputFormatError(
                path,
                f"expected {expect.describe()}, found {len(tokens)}",
                line=number,
                frame=name,
            )
        row = [_to_float(tok, k, path, number, name) for k, tok in enumerate(tokens, 1)]
        if name is not None:
            names.append(name)
        rows.append(row)
        lines.append(number)
    values = np.array(rows, dtype=np.float64).reshape(len(rows), expect.ncols or 0)
    return (names if expect.name_column else None), values, np.array(lines, dtype=np.int64)


def _to_float(token: str, k: int, path, line: int, frame: str | None) -> float:
    # ASCII only and no digit separators: the token grammar of NumPy's tokenizer (which the
    # fast path uses) and of Python's float() agree on it.
    value = None
    if token.isascii() and "_" not in token:
        with contextlib.suppress(ValueError):
            value = float(token)
    if value is None:
        shown = token if len(token) <= 20 else token[:17] + "..."
        raise InputFormatError(
            path, f"value {k} is {shown!r}, expected a number", line=line, frame=frame
        )
    if not np.isfinite(value):
        raise InputFormatError(
            path,
            f"value {k} is {quote(token)}; NaN and infinite values are not allowed",
            line=line,
            frame=frame,
        )
    if abs(value) > MAX_ABS_COORDINATE:
        raise InputFormatError(
            path,
            f"value {k} is {quote(token)}, beyond +-{MAX_ABS_COORDINATE:g} (mm or pixels): no "
            "sensor sees that far; check the file's units",
            line=line,
            frame=frame,
        )
    return value


# --------------------------------------------------------------------------------------------
# Reading files
# --------------------------------------------------------------------------------------------
@dataclass
class JointsFile:
    """Joints read from a file, in handbench's canonical camera frame.

    Attributes:
        path: where they came from (for messages).
        fmt: the format they were read as (one of :data:`FORMATS`, never ``auto``).
        joints_mm: (F, J, 3) float64 camera mm, x right, y down, z forward.
        frame_ids: (F,) str handbench frame ids, or None when the file has none (matched by
            order to the ground truth).
        lines: (F,) 1-based line numbers, or None (``npy``).
        meta: header fields of a handbench file (``dataset``, ``layout``, ...), else empty.
    """

    path: str
    fmt: str
    joints_mm: np.ndarray
    frame_ids: np.ndarray | None = None
    lines: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def where(self, row: int) -> dict:
        """``line=`` / ``frame=`` keywords for an :class:`InputFormatError` about ``row``."""
        if self.lines is not None:
            return {"line": int(self.lines[row])}
        return {"frame": f"#{row} (0-based)"}


def read_bytes(path) -> bytes:
    """The bytes of ``path``, or a one-line error when it is missing, a folder, not a regular
    file (a FIFO would block) or empty. A UTF-8 byte-order mark at the start is dropped."""
    path = Path(path)
    if not path.exists():
        raise InputFormatError(path, "no such file")
    if path.is_dir():
        raise InputFormatError(path, "is a folder, expected a file")
    try:
        data = read_regular(path)
    except NotRegularFile as exc:
        raise InputFormatError(path, f"{exc}; expected a file") from None
    except OSError as exc:
        raise InputFormatError(path, f"cannot be read: {exc.strerror or exc}") from None
    data = data.removeprefix(UTF8_BOM)  # Windows editors write one; it is not the first name
    if not data or data.isspace():
        raise InputFormatError(path, "is empty; expected one line per frame")
    return data


def read_head(path, size: int = 1 << 16) -> bytes:
    """The first ``size`` bytes of ``path`` (enough to tell its format and read its header),
    opened without blocking: a FIFO or device is refused, not waited on.

    Raises:
        OSError: as :func:`handbench.core.atomic.open_regular` (``NotRegularFile`` included).
    """
    with open(open_regular(path), "rb") as fh:
        return fh.read(size)


def detect_format(path, data: bytes | None = None) -> str:
    """Guess the format of ``path`` from its suffix and first data line.

    Returns:
        ``npy``, ``zip``, ``handbench``, ``hands2017`` (a name column) or ``uvd`` (numbers
        only; the community format).
    """
    path = Path(path)
    if data is None:
        data = read_bytes(path)
    if data.startswith(b"\x93NUMPY") or path.suffix.lower() == ".npy":
        return "npy"
    if data.startswith(b"PK\x03\x04") or path.suffix.lower() == ".zip":
        return "zip"
    first = _first_data_line(data)
    if first is None:
        if data.lstrip().startswith(HANDBENCH_MAGIC.encode()):
            return "handbench"
        raise InputFormatError(path, "holds no data lines; expected one line per frame")
    if first[0].startswith(HANDBENCH_MAGIC.encode()):
        return "handbench"
    token = first[0].split()[0].decode("utf-8", "replace")
    return "uvd" if _is_number(token) else "hands2017"


def read_joints(
    path,
    *,
    fmt: str = "auto",
    dataset: str | None = None,
    allowed_joints: tuple[int, ...] | None = None,
) -> JointsFile:
    """Read joints from any supported file (see the module docstring).

    Args:
        path: the file.
        fmt: one of :data:`FORMATS`.
        dataset: the dataset (its camera converts ``uvd`` and its convention ``xyz``); may be
            None for formats that do not need it.
        allowed_joints: joint counts accepted (default: those of the dataset's layouts).

    Returns:
        A :class:`JointsFile` in the canonical camera frame.
    """
    got = _read_any(path, fmt, dataset, allowed_joints)
    if len(got.joints_mm) == 0:
        raise InputFormatError(path, "holds no frames; expected one line per frame")
    return got


def _read_any(path, fmt, dataset, allowed_joints) -> JointsFile:
    if fmt not in FORMATS:
        raise HandbenchError(f"unknown format {fmt!r}: use one of {', '.join(FORMATS)}")
    data = read_bytes(path)
    detected = detect_format(path, data)
    if fmt == "community":
        fmt = "uvd"
    if fmt == "auto":
        fmt = detected
    elif fmt == "xyz" and detected in ("handbench", "hands2017"):
        fmt = detected  # both are xyz; their layout is detected
    if dataset is not None:
        check_dataset(dataset)
    if allowed_joints is None and dataset is not None:
        allowed_joints = dataset_joint_counts(dataset)
    if fmt == "npy":
        return _read_npy(path, data, allowed_joints)
    if fmt == "zip":
        name = "result.txt"
        member = read_zip_member(path, name)
        return _read_named(f"{path}/{name}", member, dataset, allowed_joints, "zip")
    if fmt == "handbench":
        return _read_handbench(path, data, dataset)
    if fmt == "hands2017":
        return _read_named(path, data, dataset, allowed_joints, "hands2017")
    # Number-only lines: uvd (community) or xyz.
    first = _first_data_line(data)
    if first is not None and not _is_number(first[0].split()[0].decode("utf-8", "replace")):
        raise InputFormatError(
            path,
            f"starts with a frame name; the {fmt} format has numbers only "
            "(use --format hands2017 or handbench)",
            line=first[1],
        )
    coords = "u v d" if fmt == "uvd" else "x y z"
    table = parse_table(data, path, allowed_joints=allowed_joints, coords=coords)
    joints = _frames(table, path).reshape(len(table.values), -1, 3)
    if fmt == "uvd":
        if dataset is None:
            raise HandbenchError(f"{path}: uvd files need the dataset's camera; pass --dataset")
        cam = CAMERAS[dataset]
        for start in range(0, len(joints), 65536):  # in place, in blocks: no (F, J, 3) copies
            joints[start : start + 65536] = uvd_to_xyz(joints[start : start + 65536], cam)
    elif dataset is None:
        raise HandbenchError(
            f"{path}: xyz files are read in the dataset's own convention "
            "(NYU: y up); pass --dataset"
        )
    else:
        joints = native_to_canonical(joints, CAMERAS[dataset])
    return JointsFile(str(path), fmt, joints, None, table.lines)


def _frames(table: Table, path) -> np.ndarray:
    if not len(table.values):
        raise InputFormatError(path, "holds no frames; expected one line per frame")
    return table.values


def _read_named(path, data: bytes, dataset, allowed_joints, fmt) -> JointsFile:
    # frame\images\image_D00000001.png<TAB>x1<TAB>y1<TAB>z1 ... x21<TAB>y21<TAB>z21[<TAB>]
    table = parse_table(data, path, name_column="ws", allowed_joints=allowed_joints)
    ids = id_array(normalize_frame_ids(table.names, dataset))
    joints = _frames(table, path).reshape(len(table.values), -1, 3)
    if dataset is not None and CAMERAS[dataset].native_y_up:
        joints = native_to_canonical(joints, CAMERAS[dataset])
    return JointsFile(str(path), fmt, joints, ids, table.lines)


def _read_handbench(path, data: bytes, dataset) -> JointsFile:
    # # handbench-predictions v1 dataset=nyu layout=nyu36 units=mm frame=camera-canonical-y-down
    # test/depth_1_0000001.png<TAB>-56.1234 -12.5000 736.4170 ...
    meta, start, first_line = _parse_header(path, data)
    if dataset is not None and meta["dataset"] != dataset:
        raise InputFormatError(
            path, f"holds predictions for dataset {meta['dataset']!r}, not {dataset!r}", line=1
        )
    layout = get_layout(meta["layout"])
    table = parse_table(
        data,
        path,
        name_column="tab",
        ncols=3 * layout.num_joints,
        start=start,
        first_line=first_line,
    )
    joints = _frames(table, path).reshape(len(table.values), layout.num_joints, 3)
    ids = id_array(normalize_frame_ids(table.names))  # backslashes: as in HANDS2017 files
    return JointsFile(str(path), "handbench", joints, ids, table.lines, meta)


def read_header(path, data: bytes | None = None) -> dict:
    """The header fields of a handbench prediction file (``dataset``, ``layout``, ...)."""
    return _parse_header(path, read_bytes(path) if data is None else data)[0]


def header_store(meta: dict) -> Path | None:
    """The prepared store a handbench prediction file was made for (its ``store=``), or None."""
    return Path(urllib.parse.unquote(meta["store"])) if meta.get("store") else None


def _parse_header(path, data: bytes) -> tuple[dict, int, int]:
    end = data.find(b"\n")
    end = len(data) if end == -1 else end + 1
    try:
        header = data[:end].decode("utf-8").strip()
    except UnicodeDecodeError:
        raise InputFormatError(path, "the header line is not UTF-8 text", line=1) from None
    example = f"{HANDBENCH_MAGIC} {HANDBENCH_VERSION} dataset=nyu layout=nyu36 units=mm frame=..."
    if not header.startswith(HANDBENCH_MAGIC):
        raise InputFormatError(path, f"expected the header line {example!r}", line=1)
    fields = header[len(HANDBENCH_MAGIC) :].split()
    if not fields or fields[0] != HANDBENCH_VERSION:
        found = fields[0] if fields else "none"
        raise InputFormatError(
            path,
            f"handbench-predictions version {found!r} is not supported "
            f"(this handbench reads {HANDBENCH_VERSION})",
            line=1,
        )
    meta = {"version": fields[0]}
    for item in fields[1:]:
        key, sep, value = item.partition("=")
        if not sep or not key or not value:
            raise InputFormatError(path, f"header field {item!r} is not key=value", line=1)
        meta[key] = value
    for key in ("dataset", "layout", "units", "frame"):
        if key not in meta:
            raise InputFormatError(
                path, f"the header lacks {key}=...; expected {example!r}", line=1
            )
    if meta["units"] != "mm":
        raise InputFormatError(path, f"units={meta['units']} is not supported (mm)", line=1)
    if meta["frame"] != HANDBENCH_FRAME:
        raise InputFormatError(
            path, f"frame={meta['frame']} is not supported ({HANDBENCH_FRAME})", line=1
        )
    if meta["dataset"] not in CAMERAS:
        raise InputFormatError(
            path, f"unknown dataset={meta['dataset']}; known: {', '.join(sorted(CAMERAS))}", line=1
        )
    try:
        get_layout(meta["layout"])
    except HandbenchError as exc:
        raise InputFormatError(path, str(exc), line=1) from None
    return meta, end, 2


def _npy_declared_bytes(data: bytes) -> tuple[int, int] | None:
    """(bytes the header of a .npy file declares for its array, bytes the file holds after the
    header), or None when the header cannot be read (np.load then says why)."""
    fh = io.BytesIO(data)
    fmt = np.lib.format
    try:
        version = fmt.read_magic(fh)
        read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, _, dtype = read(fh)
    except Exception:  # np.load reports a damaged header (or a version 3) itself
        return None
    if dtype.hasobject:  # a pickle, whose size the header does not give: np.load refuses it
        return None
    count = 1
    for dim in shape:
        count *= int(dim)
    return count * dtype.itemsize, len(data) - fh.tell()


def _read_npy(path, data: bytes, allowed_joints) -> JointsFile:
    declared = _npy_declared_bytes(data)
    if declared is not None and declared[0] != declared[1]:
        # np.load would allocate what the header says before finding the data short.
        raise InputFormatError(
            path,
            f"the .npy header declares {declared[0]} bytes of data but the file holds "
            f"{declared[1]}; the file is damaged: write it again",
        )
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError, EOFError, OSError ... on bad files
        raise InputFormatError(path, f"is not a readable .npy array ({exc})") from None
    if not isinstance(array, np.ndarray) or array.dtype.kind not in "iuf":
        raise InputFormatError(
            path,
            f"holds {getattr(array, 'dtype', type(array))} data; "
            "expected a float array (F, J, 3) of xyz mm",
        )
    if array.ndim == 2 and array.shape[1] % 3 == 0:
        array = array.reshape(array.shape[0], -1, 3)
    if array.ndim != 3 or array.shape[2] != 3 or array.shape[0] == 0 or array.shape[1] == 0:
        raise InputFormatError(path, f"has shape {array.shape}; expected (F, J, 3) xyz mm")
    if allowed_joints is not None and array.shape[1] not in allowed_joints:
        counts = " or ".join(str(j) for j in allowed_joints)
        raise InputFormatError(path, f"has {array.shape[1]} joints, expected {counts}")
    array = array.astype(np.float64)
    bad = unusable_frames(array)
    if bad.size:
        raise InputFormatError(
            path,
            f"holds NaN, infinite or absurd values (beyond +-{MAX_ABS_COORDINATE:g} mm) in "
            f"{bad.size} frames",
            frame=f"#{bad[0]} (0-based)",
        )
    return JointsFile(str(path), "npy", array)


#: Most bytes :func:`read_zip_member` unpacks by default: the official HANDS2017 test set
#: (295,510 frames) at 2048 bytes per line, more than any writer's precision needs.
MAX_MEMBER_BYTES = 2048 * 295_510


def read_zip_member(path, name: str, *, max_bytes: int = MAX_MEMBER_BYTES) -> bytes:
    """The bytes of ``name`` at the root of zip ``path``, with one-line errors.

    ``max_bytes`` bounds what is unpacked by the size the member declares, before reading it
    (zipfile then refuses data beyond the declared size).

    Raises:
        InputFormatError: not a zip, ``name`` missing, found only inside a folder (it must be
            at the zip's root), held twice (unzip and servers read the last one), or declaring
            more than ``max_bytes``.
    """
    try:
        with open(open_regular(path), "rb") as fh, zipfile.ZipFile(fh) as zf:
            infos = [i for i in zf.infolist() if not i.is_dir()]
            same = [i for i in infos if i.filename == name]
            if len(same) > 1:
                raise InputFormatError(
                    path,
                    f"holds {len(same)} members named {name} (unzip and the server read the last "
                    "one); write the zip again with one",
                )
            member = same[0] if same else None
            if member is None:
                nested = [i.filename for i in infos if i.filename.rsplit("/", 1)[-1] == name]
                if nested:
                    raise InputFormatError(
                        path,
                        f"{name} must be at the zip's root, found {quote(nested[0])}; "
                        f"zip the file itself (cd into the folder, then zip x.zip {name})",
                    )
                found = ", ".join(quote(i.filename) for i in infos[:5]) or "nothing"
                raise InputFormatError(path, f"holds no {name} at its root (found {found})")
            if member.file_size > max_bytes:
                raise InputFormatError(
                    path,
                    f"{name} unpacks to {member.file_size} bytes; "
                    f"more than {max_bytes} is not a results file",
                )
            return zf.read(member)
    except InputFormatError:
        raise
    except FileNotFoundError:
        raise InputFormatError(path, "no such file") from None
    except NotRegularFile as exc:
        raise InputFormatError(path, f"{exc}; expected a zip file") from None
    except Exception as exc:  # BadZipFile, zlib.error, EOFError, NotImplementedError, ...
        raise InputFormatError(path, f"is not a readable zip file ({exc})") from None


def read_predictions(path) -> tuple[np.ndarray, np.ndarray, dict]:
    """Read a handbench prediction file (see :func:`write_predictions`).

    Returns:
        ``(frame_ids, joints_mm, meta)``: (F,) object array of str frame ids (kept exactly;
        a fixed-width ``<U`` array would be slow to build and drop trailing NULs), (F, J, 3)
        float64 canonical camera mm, and the header fields (``dataset``, ``layout``,
        ``units``, ``frame``, ``version``, and any others).
    """
    data = read_bytes(path)
    got = _read_handbench(path, data, None)
    return got.frame_ids, got.joints_mm, got.meta


def read_frame_list(path, dataset: str | None = None) -> np.ndarray:
    """A test list: one frame id per line (``test/depth_1_0000001.png``), in order.

    Returns:
        (F,) str normalised frame ids.

    Raises:
        InputFormatError: empty list or a repeated frame.
    """
    data = read_bytes(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise InputFormatError(path, "is not UTF-8 text", line=line) from None
    ids, seen = [], {}
    for number, raw in enumerate(text.split("\n"), 1):
        entry = raw.strip()
        if not entry or entry.startswith("#"):
            continue
        frame_id = normalize_frame_id(entry, dataset)
        if frame_id in seen:
            raise InputFormatError(
                path,
                f"frame {quote(frame_id)} is listed again (first at line {seen[frame_id]})",
                line=number,
            )
        seen[frame_id] = number
        ids.append(frame_id)
    return id_array(ids)


def read_subjects(path, dataset: str | None = None) -> dict[str, tuple[str, bool | None]]:
    """A frame -> subject map: lines ``FRAME_ID SUBJECT [seen|unseen]`` (``#`` comments).

    The fields are read from the right, so frame ids may hold spaces.

    Returns:
        ``{frame_id: (subject, seen)}``, ``seen`` True/False or None when not given.
    """
    data = read_bytes(path)
    text = data.decode("utf-8", "replace")
    out: dict[str, tuple[str, bool | None]] = {}
    for number, raw in enumerate(text.split("\n"), 1):
        entry = raw.strip()
        if not entry or entry.startswith("#"):
            continue
        parts = entry.rsplit(None, 2)
        seen = None
        if len(parts) == 3 and parts[2].lower() in ("seen", "unseen"):
            seen = parts[2].lower() == "seen"
            parts = parts[:2]
        elif len(parts) == 3:
            parts = [f"{parts[0]} {parts[1]}", parts[2]]
        if len(parts) != 2:
            raise InputFormatError(path, "expected FRAME_ID SUBJECT [seen|unseen]", line=number)
        frame_id = normalize_frame_id(parts[0], dataset)
        if frame_id in out:
            raise InputFormatError(path, f"frame {quote(frame_id)} is listed twice", line=number)
        out[frame_id] = (parts[1], seen)
    if not out:
        raise InputFormatError(path, "lists no frames; expected FRAME_ID SUBJECT [seen|unseen]")
    return out


def normalize_frame_id(name: str, dataset: str | None = None) -> str:
    """A frame name as handbench's frame id: POSIX slashes, no leading ``./``.

    HANDS2017 names without a folder (``image_D00000001.png``, as in the annotation files and
    BoundingBox.txt) are test frames: they become ``frame/images/image_D00000001.png``.
    """
    frame_id = name.replace("\\", "/")
    while frame_id.startswith("./"):
        frame_id = frame_id[2:]
    if dataset == "hands2017" and "/" not in frame_id:
        frame_id = f"{HANDS2017_TEST_DIR}/{frame_id}"
    return frame_id


def id_array(frame_ids) -> np.ndarray:
    """(F,) object array of str frame ids (cheap to build for 300k ids, unlike a '<U' array)."""
    out = np.empty(len(frame_ids), dtype=object)
    out[:] = [str(f) for f in frame_ids]
    return out


def normalize_frame_ids(names: list[str], dataset: str | None = None) -> list[str]:
    """:func:`normalize_frame_id` of each name (a fast path for 300k-line files)."""
    ids = [n.replace("\\", "/") for n in names]
    if any(i.startswith("./") for i in ids):
        ids = [normalize_frame_id(i) for i in ids]
    if dataset == "hands2017":
        prefix = f"{HANDS2017_TEST_DIR}/"
        ids = [i if "/" in i else prefix + i for i in ids]
    return ids


def nyu_test_frame_ids(count: int = NYU_TEST_FRAMES) -> np.ndarray:
    """The NYU test list: ``test/depth_1_0000001.png`` ... (Kinect 1, as the field evaluates)."""
    return id_array([f"test/depth_1_{i:07d}.png" for i in range(1, count + 1)])


def nyu_frame_numbers(frame_ids) -> np.ndarray | None:
    """1-based NYU test frame numbers of ``test/depth_1_NNNNNNN.png`` ids, or None if any other."""
    numbers = []
    for frame_id in frame_ids:
        match = _NYU_TEST_ID.fullmatch(str(frame_id))
        if match is None:
            return None
        numbers.append(int(match.group(1)))
    return np.array(numbers, dtype=np.int64)


# --------------------------------------------------------------------------------------------
# Datasets and layouts
# --------------------------------------------------------------------------------------------
def check_dataset(dataset: str) -> str:
    """``dataset`` if handbench knows its camera, else a one-line error listing the known ones."""
    if dataset not in CAMERAS:
        raise HandbenchError(
            f"unknown dataset {dataset!r}: known datasets are {', '.join(sorted(CAMERAS))}"
        )
    return dataset


def dataset_joint_counts(dataset: str) -> tuple[int, ...]:
    """Joint counts of a dataset's files: its evaluation layout first (NYU: 14, then 36)."""
    counts = [
        get_layout(DATASET_EVAL_LAYOUT[dataset]).num_joints,
        get_layout(DATASET_LAYOUT[dataset]).num_joints,
    ]
    return tuple(dict.fromkeys(counts))


def infer_layout(dataset: str, num_joints: int, source="") -> str:
    """The layout of ``dataset`` with ``num_joints`` joints (NYU: 14 -> nyu14, 36 -> nyu36)."""
    for name in (DATASET_EVAL_LAYOUT[dataset], DATASET_LAYOUT[dataset]):
        if get_layout(name).num_joints == num_joints:
            return name
    counts = " or ".join(str(j) for j in dataset_joint_counts(dataset))
    where = f"{source}: " if source else ""
    raise HandbenchError(f"{where}has {num_joints} joints; {dataset} files have {counts}")


# --------------------------------------------------------------------------------------------
# Writing files
# --------------------------------------------------------------------------------------------
def write_predictions(path, frame_ids, joints_mm, *, dataset: str, layout: str, store=None) -> None:
    """Write a handbench prediction file atomically.

    Args:
        path: output file.
        frame_ids: (F,) handbench frame ids: unique, printable (no TAB, newline or control
            characters; spaces inside are fine), no surrounding spaces or leading ``#``, and
            as :func:`normalize_frame_id` leaves them (``/``, no leading ``./``), so that they
            read back unchanged.
        joints_mm: (F, J, 3) canonical camera mm (x right, y down, z forward), finite.
        dataset: the dataset name (``nyu`` ...).
        layout: the joint layout name of ``joints_mm`` (``nyu36`` ...); J must match it.
        store: the prepared store predicted, recorded in the header as ``store=`` (absolute,
            percent-encoded; :func:`header_store` reads it back), so that ``handbench submit``
            takes the expected frames from it.
    """
    check_dataset(dataset)
    lay = get_layout(layout)
    joints_mm = np.asarray(joints_mm, dtype=np.float64)
    ids_in = frame_ids.reshape(-1).tolist() if isinstance(frame_ids, np.ndarray) else frame_ids
    frame_ids = [str(f) for f in ids_in]
    if joints_mm.ndim != 3 or joints_mm.shape[1:] != (lay.num_joints, 3):
        raise HandbenchError(
            f"joints_mm has shape {joints_mm.shape}; layout {layout} needs (F, {lay.num_joints}, 3)"
        )
    if len(frame_ids) != joints_mm.shape[0]:
        raise HandbenchError(f"{len(frame_ids)} frame ids for {joints_mm.shape[0]} frames")
    seen: set[str] = set()
    for frame_id in frame_ids:
        if (
            not frame_id
            or frame_id != frame_id.strip()
            or frame_id.startswith("#")
            or not frame_id.isprintable()  # TAB, newlines, NUL, Unicode separators
        ):
            raise HandbenchError(
                f"frame id {quote(frame_id)} cannot be written: ids must be non-empty and "
                "printable (no TAB, newline or control characters), without surrounding spaces "
                "or a leading '#'"
            )
        if normalize_frame_id(frame_id) != frame_id:
            # Read back (read_predictions), it would become another id: write the readers' ids.
            raise HandbenchError(
                f"frame id {quote(frame_id)} cannot be written: it reads back as "
                f"{quote(normalize_frame_id(frame_id))} (frame ids use / and no leading ./)"
            )
        if frame_id in seen:
            raise HandbenchError(f"frame id {quote(frame_id)} appears twice")
        seen.add(frame_id)
    _check_finite(joints_mm, frame_ids)
    header = (
        f"{HANDBENCH_MAGIC} {HANDBENCH_VERSION} dataset={dataset} layout={layout} units=mm "
        f"frame={HANDBENCH_FRAME} joints={lay.num_joints} frames={len(frame_ids)}"
    )
    if store is not None:
        header += f" store={urllib.parse.quote(str(Path(store).expanduser().resolve()))}"
    header += "\n"
    body = format_rows(
        joints_mm.reshape(len(frame_ids), -1),
        HANDBENCH_DECIMALS,
        " ",
        names=frame_ids,
        name_sep="\t",
    )
    atomic_write_text(path, header + body)


def write_community(path, joints_mm, *, dataset: str, layout: str | None = None) -> None:
    """Write the community results format (uvd lines, 3 decimals) atomically.

    Args:
        path: output file.
        joints_mm: (F, J, 3) canonical camera mm, ordered as the dataset's test list. For NYU,
            the 14 evaluation joints, or the 36 joints (reduced to the 14).
        dataset: ``nyu``, ``icvl``, ``msra`` (any dataset with a camera works).
        layout: the layout of ``joints_mm`` when it is not the dataset's evaluation layout.
    """
    check_dataset(dataset)
    joints_mm = np.asarray(joints_mm, dtype=np.float64)
    if joints_mm.ndim != 3 or joints_mm.shape[-1] != 3 or joints_mm.shape[0] == 0:
        raise HandbenchError(f"joints_mm has shape {joints_mm.shape}; expected (F, J, 3)")
    eval_layout = DATASET_EVAL_LAYOUT[dataset]
    layout = layout or infer_layout(dataset, joints_mm.shape[1])
    if get_layout(layout).num_joints != joints_mm.shape[1]:
        raise HandbenchError(
            f"joints_mm has {joints_mm.shape[1]} joints; layout {layout} has "
            f"{get_layout(layout).num_joints}"
        )
    joints_mm = convert_joints(joints_mm, layout, eval_layout)
    _check_finite(joints_mm, None)
    if np.any(joints_mm[..., 2] <= 0):
        raise HandbenchError("joints_mm has joints at z <= 0, which have no uvd projection")
    uvd = xyz_to_uvd(joints_mm, CAMERAS[dataset]).reshape(len(joints_mm), -1)
    atomic_write_text(path, format_rows(uvd, COMMUNITY_DECIMALS, " "))


def format_rows(
    values: np.ndarray,
    decimals: int,
    sep: str,
    *,
    names=None,
    name_sep="\t",
    trailing: str = "",
    line_end: str = "\n",
) -> str:
    """Text lines of ``values`` (R, K) with fixed decimals, optionally behind a name column."""
    values = np.asarray(values, dtype=np.float64)
    rows, ncols = values.shape
    number = f"%.{decimals}f"
    line = sep.join([number] * ncols) + trailing + line_end
    if names is not None:
        line = "%s" + name_sep + line
    parts = []
    block = 4096
    for start in range(0, rows, block):
        chunk = values[start : start + block]
        if names is None:
            flat = chunk.ravel().tolist()
        else:
            flat = [
                x
                for name, row in zip(names[start : start + block], chunk.tolist(), strict=True)
                for x in (name, *row)
            ]
        parts.append((line * len(chunk)) % tuple(flat))
    return "".join(parts)


def unusable_frames(joints_mm: np.ndarray) -> np.ndarray:
    """Indices of the frames of ``joints_mm`` (F, ...) holding NaN, inf or a value beyond
    :data:`MAX_ABS_COORDINATE`."""
    ok = np.abs(joints_mm) <= MAX_ABS_COORDINATE  # False for NaN too
    return np.flatnonzero(~ok.reshape(len(joints_mm), -1).all(axis=1))


def _check_finite(joints_mm: np.ndarray, frame_ids) -> None:
    bad = unusable_frames(joints_mm)
    if bad.size:
        frame = frame_ids[bad[0]] if frame_ids is not None else f"#{bad[0]} (0-based)"
        raise HandbenchError(
            f"joints_mm holds NaN, infinite or absurd values (beyond +-{MAX_ABS_COORDINATE:g} "
            f"mm) in {bad.size} frames (first: {frame})"
        )


def _first_data_line(data: bytes) -> tuple[bytes, int] | None:
    """The first line that is neither blank nor a comment (with its 1-based number)."""
    pos, number = 0, 1
    while pos < len(data):
        end = data.find(b"\n", pos)
        end = len(data) if end == -1 else end
        line = data[pos:end].strip()
        if line and not line.startswith(b"#"):
            return line, number
        if line.startswith(HANDBENCH_MAGIC.encode()):
            return line, number
        pos, number = end + 1, number + 1
    return None


def _is_number(token: str) -> bool:
    if not token.isascii() or "_" in token:
        return False
    try:
        float(token)
    except ValueError:
        return False
    return True


__all__ = [
    "FORMATS",
    "JointsFile",
    "Table",
    "detect_format",
    "normalize_frame_id",
    "parse_table",
    "read_frame_list",
    "read_joints",
    "read_predictions",
    "read_subjects",
    "read_zip_member",
    "write_community",
    "write_predictions",
]


# --------------------------------------------------------------------------------------------
# Ground truth and frame matching
# --------------------------------------------------------------------------------------------
@dataclass
class GroundTruth:
    """Ground truth to score against, in the canonical camera frame.

    Attributes:
        source: where it came from (a store or file path), for messages.
        dataset: the dataset name.
        layout: the joint layout name of ``joints_mm``.
        joints_mm: (F, J, 3) float64 camera mm.
        frame_ids: (F,) str frame ids, or None (a community file without a test list).
        subjects: (F,) str subject per frame, or None when unknown.
        skipped: frame ids the store skipped when it was prepared and that are not scored:
            predictions for them are ignored.
        kind: ``"store"`` or the file format.
        excluded: frames of the store left out of the scores: skipped by ``handbench prepare``
            and without ground truth or reference centre (so without a prediction from
            ``handbench predict``).
    """

    source: str
    dataset: str
    layout: str
    joints_mm: np.ndarray
    frame_ids: np.ndarray | None = None
    subjects: np.ndarray | None = None
    skipped: frozenset = frozenset()
    kind: str = "store"
    excluded: int = 0


def load_ground_truth(
    gt=None,
    *,
    dataset: str | None = None,
    fmt: str = "auto",
    test_list=None,
) -> GroundTruth:
    """Ground truth from a prepared store, a store-like object or a text file.

    Args:
        gt: a prepared store path (a folder / ``*.zarr``), an object with the store API
            (``frame_ids``, ``subjects``, ``joints_mm``, ``dataset``, ``layout``, ``attrs``), a
            ground-truth file (community uvd lines, HANDS2017 annotation lines, a handbench
            file, ``.npy``), or None for ``handbench.paths.default_store(dataset, "test")``.
        dataset: the dataset; required for community files and when ``gt`` is None.
        fmt: the file format (:data:`FORMATS`), for files.
        test_list: a test list file (one frame id per line) naming the lines of a file
            without ids; for NYU the standard 8,252-frame list is the default.

    Returns:
        A :class:`GroundTruth` with all joints finite.
    """
    if dataset is not None:
        check_dataset(dataset)
    if gt is None:
        if dataset is None:
            raise HandbenchError("pass --gt (a prepared store or ground-truth file) or --dataset")
        from handbench.paths import default_store

        path = default_store(dataset, "test")
        if not path.exists():
            raise HandbenchError(
                f"no --gt given and no prepared test store at {path}; run `handbench prepare "
                f"{dataset} --split test` or pass --gt STORE_OR_FILE"
            )
        truth = _from_store(_open_store(path), str(path), dataset)
    elif not isinstance(gt, (str, Path)):
        truth = _from_store(gt, str(getattr(gt, "path", type(gt).__name__)), dataset)
    elif Path(gt).is_dir() or Path(gt).suffix == ".zarr":
        if not Path(gt).exists():
            raise HandbenchError(f"{gt}: no such prepared store")
        truth = _from_store(_open_store(gt), str(gt), dataset)
    else:
        truth = _from_file(Path(gt), dataset, fmt, test_list)
    bad = np.flatnonzero(~np.isfinite(truth.joints_mm).all(axis=(1, 2)))
    if bad.size:
        first = truth.frame_ids[bad[0]] if truth.frame_ids is not None else f"#{bad[0]}"
        raise HandbenchError(
            f"{truth.source}: {bad.size} of {len(truth.joints_mm)} frames have no ground-truth "
            f"joints (first: {first}); is this split annotated?"
        )
    bad = unusable_frames(truth.joints_mm)
    if bad.size:
        first = truth.frame_ids[bad[0]] if truth.frame_ids is not None else f"#{bad[0]}"
        raise HandbenchError(
            f"{truth.source}: {bad.size} frames have ground-truth joints beyond "
            f"+-{MAX_ABS_COORDINATE:g} mm (first: {first}); check the annotations"
        )
    return truth


def _open_store(path):
    try:
        from handbench.storage import open_prepared
    except ImportError as exc:  # the store module is optional at import time
        raise HandbenchError(f"{path}: cannot open prepared stores ({exc})") from None
    return open_prepared(path)


def _from_store(store, source: str, dataset: str | None) -> GroundTruth:
    store_dataset = str(store.dataset)
    if dataset is not None and store_dataset != dataset:
        raise HandbenchError(f"{source} is a {store_dataset} store, not {dataset}")
    check_dataset(store_dataset)
    joints = np.asarray(store.joints_mm[:], dtype=np.float64)  # one read of a lazy array
    frame_ids = id_array(np.asarray(store.frame_ids).tolist())
    subjects = getattr(store, "subjects", None)
    if subjects is not None:
        subjects = as_str_array(subjects)
        if not np.any(subjects != ""):
            subjects = None
    if subjects is None and store_dataset == "nyu":
        subjects = _nyu_subjects(frame_ids)
    attrs = getattr(store, "attrs", None) or {}
    # Frames the store left out when it was prepared (a store that keeps a row for every frame,
    # valid or not, has none): predictions for them are ignored rather than called extra.
    skipped = frozenset(str(s.get("frame_id")) for s in attrs.get("skipped", []) or [])
    if skipped:
        skipped = skipped - set(frame_ids.tolist())
    if joints.ndim != 3 or joints.shape[2] != 3 or len(joints) != len(frame_ids):
        raise HandbenchError(
            f"{source}: joints_mm {joints.shape} do not match {len(frame_ids)} frame ids"
        )
    # A frame prepare skipped keeps its row; without ground truth it cannot be scored, and
    # without a reference centre handbench predict writes no joints for it: both are left out
    # of the scores (counted), the same for every method. A skipped frame with both is scored
    # with its prediction (handbench predict puts it at the reference centre).
    valid = getattr(store, "valid", None)
    ref = getattr(store, "ref_center_mm", None)
    excluded = np.zeros(len(joints), dtype=bool)
    if valid is not None:
        excluded = ~np.asarray(valid, dtype=bool) & ~np.isfinite(joints).all(axis=(1, 2))
        if ref is not None:
            excluded |= ~np.asarray(valid, dtype=bool) & ~np.isfinite(np.asarray(ref)).all(axis=1)
    if excluded.any():
        keep = ~excluded
        skipped = skipped | frozenset(frame_ids[excluded].tolist())
        joints, frame_ids = joints[keep], frame_ids[keep]
        subjects = subjects[keep] if subjects is not None else None
    if len(joints) == 0:
        raise HandbenchError(f"{source}: the store holds no frames")
    layout = str(store.layout)
    get_layout(layout)
    return GroundTruth(
        source,
        store_dataset,
        layout,
        joints,
        frame_ids,
        subjects,
        skipped,
        "store",
        int(excluded.sum()),
    )


def _from_file(path: Path, dataset: str | None, fmt: str, test_list) -> GroundTruth:
    data = read_bytes(path)
    detected = detect_format(path, data) if fmt in ("auto", "xyz") else fmt
    if dataset is None:
        if detected == "handbench":
            dataset = _parse_header(path, data)[0]["dataset"]
        elif detected == "hands2017":
            dataset = "hands2017"  # image_D%08d.png annotation lines
        else:
            raise HandbenchError(
                f"{path}: pass --dataset to read this ground truth (the camera converts uvd lines)"
            )
    got = read_joints(path, fmt=fmt, dataset=dataset)
    layout = got.meta.get("layout") or infer_layout(dataset, got.joints_mm.shape[1], str(path))
    frame_ids = got.frame_ids
    if frame_ids is not None:
        _check_unique(got)
    elif test_list is not None:
        frame_ids = read_frame_list(test_list, dataset)
        if len(frame_ids) != len(got.joints_mm):
            raise HandbenchError(
                f"{test_list}: lists {len(frame_ids)} frames, the ground truth "
                f"{path} has {len(got.joints_mm)}"
            )
    elif dataset == "nyu" and len(got.joints_mm) == NYU_TEST_FRAMES:
        frame_ids = nyu_test_frame_ids()
    subjects = _nyu_subjects(frame_ids) if frame_ids is not None and dataset == "nyu" else None
    return GroundTruth(
        str(path), dataset, layout, got.joints_mm, frame_ids, subjects, frozenset(), got.fmt
    )


def _nyu_subjects(frame_ids) -> np.ndarray | None:
    """NYU's two test subjects from ``test/depth_1_NNNNNNN.png`` ids (None for other ids)."""
    from handbench.datasets.nyu import subject_of_test_frame

    numbers = nyu_frame_numbers(frame_ids)
    return None if numbers is None else subject_of_test_frame(numbers)


def _check_unique(got: JointsFile) -> dict[str, int]:
    index: dict[str, int] = {}
    repeats = 0
    first_repeat = None
    for row, frame_id in enumerate(got.frame_ids.tolist()):
        if frame_id in index:
            repeats += 1
            if first_repeat is None:
                first_repeat = (row, frame_id)
            continue
        index[frame_id] = row
    if first_repeat is not None:
        row, frame_id = first_repeat
        first = got.where(index[frame_id])
        seen_at = f"line {first['line']}" if "line" in first else f"row {index[frame_id]}"
        raise InputFormatError(
            got.path,
            f"frame {quote(frame_id)} appears again (first at {seen_at}); "
            f"{repeats} repeated frames in all",
            **got.where(row),
        )
    return index


def align_to_ground_truth(gt: GroundTruth, pred: JointsFile, *, test_list=None):
    """Order a prediction's frames as the ground truth's.

    Frames are joined by id where the prediction names them; otherwise its lines follow
    ``test_list`` (when given, and the ground truth has ids) or the ground truth's own order.

    Returns:
        ``(joints_mm, info)``: (F_gt, J, 3) prediction in ground-truth order and
        ``{"matched_by": "frame id" | "test list" | "order", "ignored_frames": int}``.

    Raises:
        HandbenchError: a count or id set that does not match, naming how many and which
            (first few) frames are missing or extra.
    """
    info = {"matched_by": "frame id", "ignored_frames": 0}
    frame_ids = pred.frame_ids
    if frame_ids is None:
        if test_list is not None and gt.frame_ids is not None and gt.kind == "store":
            frame_ids = read_frame_list(test_list, gt.dataset)
            if len(frame_ids) != len(pred.joints_mm):
                raise HandbenchError(
                    f"{pred.path}: has {len(pred.joints_mm)} frames but the test list "
                    f"{test_list} names {len(frame_ids)}; line k is the frame on line k"
                )
            pred = JointsFile(pred.path, pred.fmt, pred.joints_mm, frame_ids, pred.lines)
            info["matched_by"] = "test list"
        else:
            if len(pred.joints_mm) != len(gt.joints_mm):
                hint = ""
                if gt.skipped:
                    hint = (
                        f"; the store skipped {len(gt.skipped)} frames when it was prepared:"
                        " pass --test-list FILE to match the lines by frame id"
                    )
                raise HandbenchError(
                    f"{pred.path}: has {len(pred.joints_mm)} frames but the ground truth "
                    f"{gt.source} has {len(gt.joints_mm)}; frames without ids are matched by "
                    f"order, so the counts must agree{hint}"
                )
            info["matched_by"] = "order"
            return pred.joints_mm, info
    if gt.frame_ids is None:
        raise HandbenchError(
            f"{pred.path} names its frames but the ground truth {gt.source} does not; pass "
            "--test-list FILE (one frame id per line, in the ground truth's order)"
        )
    if len(frame_ids) == len(gt.frame_ids) and np.array_equal(frame_ids, gt.frame_ids):
        return pred.joints_mm, info  # the common case: same frames, same order
    index = _check_unique(pred)
    rows = np.array([index.get(f, -1) for f in gt.frame_ids.tolist()], dtype=np.int64)
    missing = np.flatnonzero(rows < 0)
    if missing.size:
        first = ", ".join(gt.frame_ids[missing[:3]].tolist())
        raise HandbenchError(
            f"{pred.path}: {missing.size} of the {len(gt.frame_ids)} ground-truth frames have no "
            f"prediction (first: {first})"
        )
    if len(index) > len(rows):
        known = set(gt.frame_ids.tolist())
        extra = [f for f in index if f not in known]
        unexplained = [f for f in extra if f not in gt.skipped]
        if unexplained:
            first = ", ".join(
                f"{quote(f)} (line {pred.lines[index[f]]})" if pred.lines is not None else quote(f)
                for f in unexplained[:3]
            )
            raise HandbenchError(
                f"{pred.path}: {len(unexplained)} predicted frames are not in the ground truth "
                f"{gt.source} (first: {first})"
            )
        info["ignored_frames"] = len(extra)
    return pred.joints_mm[rows], info


# --- viewpoint angles (the community's msra_angle.txt) ----------------------------------------
def read_angles(path: Path, frame_ids, *, test_list=None) -> np.ndarray:
    """Per-frame viewpoint angles: ``yaw pitch`` (degrees) lines, for ``frame_ids``.

    The community's ``msra_angle.txt`` (xinghaochen/awesome-hand-pose-estimation
    ``evaluation/groundtruth/msra/``) holds 76,375 lines in the order of its
    ``msra_test_list.txt`` (``P0/1/000000_depth.bin`` ...: handbench's frame ids). With
    ``test_list`` the lines are joined to ``frame_ids`` through it; without, they must follow
    ``frame_ids`` line for line.

    Returns:
        (len(frame_ids), 2) float64 yaw, pitch in degrees.

    Raises:
        InputFormatError: a malformed line, a count that does not match, or a frame the list
            does not hold, named by file and line.
    """
    from handbench.datasets._text import _read_lines, read_annotation

    table = read_annotation(path, num_values=2, name_column=False, hint="expected yaw pitch")
    frame_ids = [str(f) for f in frame_ids]
    if test_list is None:
        if len(table) != len(frame_ids):
            raise InputFormatError(path, f"{len(table)} angle lines for {len(frame_ids)} frames; "
                                   "give the list the lines follow (--angle-list)")  # fmt: skip
        return table.values
    ids = [ln.strip() for ln in _read_lines(Path(test_list)) if ln.strip()]
    if len(ids) != len(table):
        raise InputFormatError(path, f"{len(table)} angle lines but {test_list} lists {len(ids)}")
    row = {f: i for i, f in enumerate(ids)}
    missing = [f for f in frame_ids if f not in row]
    if missing:
        what = f"does not list frame {missing[0]} ({len(missing)} in all)"
        raise InputFormatError(test_list, what)
    return table.values[[row[f] for f in frame_ids]]
