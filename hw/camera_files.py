"""Files of the camera side: images, PCD point clouds, camera/LIDAR calibration JSON (the SensorsCalibration
layout), intrinsics YAML (written by ``saa calib camera``), coloured clouds as PLY.

Every reader checks its input up front and names the file and the field that is wrong; OpenCV and numpy errors are
wrapped in :class:`hw.errors.ReaderError`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hw.errors import ReaderError
from hw.records import RecordError, check_transform

__all__ = [
    "PcdCloud",
    "read_extrinsic_json",
    "read_image",
    "read_intrinsics",
    "read_intrinsics_json",
    "read_intrinsics_yaml",
    "read_pcd",
    "write_image",
    "write_intrinsics_yaml",
    "write_ply",
]


def _exists(path) -> Path:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    if p.is_dir():
        raise IsADirectoryError(f"{p}: is a directory, expected a file")
    return p


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _check_png(p: Path, data: bytes) -> None:
    """A PNG's chunks are walked and their CRCs checked before OpenCV sees the file: libpng would print its own
    "libpng error" line to stderr before ours, and say less (not where, nor that the file is cut short)."""
    import zlib

    at = len(_PNG_SIGNATURE)
    while True:
        if at + 8 > len(data):
            raise ReaderError(f"{p}: PNG cut short at byte {len(data)} (no IEND chunk)")
        n = int.from_bytes(data[at:at + 4], "big")
        kind = data[at + 4:at + 8].decode("latin-1")
        end = at + 12 + n
        if end > len(data):
            raise ReaderError(f"{p}: PNG cut short at byte {len(data)}, inside its {kind} chunk at byte {at}")
        if zlib.crc32(data[at + 4:at + 8 + n]) != int.from_bytes(data[at + 8 + n:end], "big"):
            raise ReaderError(f"{p}: PNG chunk {kind} at byte {at} fails its CRC (the file is damaged)")
        if kind == "IEND":
            return
        at = end


def read_image(path, gray: bool = False) -> np.ndarray:
    """An image as uint8, BGR (H, W, 3) or, with ``gray``, (H, W)."""
    import cv2

    p = _exists(path)
    with p.open("rb") as f:
        head = f.read(len(_PNG_SIGNATURE))
    if not head:
        raise ReaderError(f"{p}: empty file (0 bytes), not an image")
    if head == _PNG_SIGNATURE:
        _check_png(p, p.read_bytes())
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if img is None:
        raise ReaderError(f"{p}: OpenCV cannot decode this file as an image")
    return img


def write_image(path, image: np.ndarray) -> Path:
    """Write an image (format from the suffix, e.g. .png); creates the folder."""
    import cv2

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), np.asarray(image)):
        raise ReaderError(f"{p}: OpenCV could not write the image")
    return p


# ---------------------------------------------------------------------- PCD
@dataclass(frozen=True, slots=True)
class PcdCloud:
    """A point cloud read from a PCD file: ``points_xyz`` (N, 3) float64 m (finite), ``intensity`` (N,) or None,
    ``n_dropped`` non-finite points removed, ``n_far`` points farther than ``PCD_MAX_POINT_RANGE_M`` removed."""

    points_xyz: np.ndarray
    intensity: np.ndarray | None
    n_dropped: int
    n_far: int = 0


# A point farther than this is damage, not a return (the longest-range LIDARs reach a few km): a float whose exponent
# was hit reads 1e37 m, and an ascii 1e308 overflowed the projection's squares into RuntimeWarnings and inf.
PCD_MAX_POINT_RANGE_M = 10_000.0


_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
              ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}


def read_pcd(path) -> PcdCloud:
    """Read a PCD v0.7 file (DATA ascii or binary; binary_compressed is not supported) with fields x y z and
    optionally intensity. Non-finite points, and points farther than ``PCD_MAX_POINT_RANGE_M``, are dropped and
    counted."""
    p = _exists(path)
    raw = p.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise ReaderError(f"{p}: PCD header ends before its DATA line (byte {pos})")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    for k in ("FIELDS", "SIZE", "TYPE", "POINTS", "DATA"):
        if k not in header:
            raise ReaderError(f"{p}: PCD header has no {k} line")
    fields = header["FIELDS"]
    per_field = {k: header.get(k, ["1"] * len(fields) if k == "COUNT" else None) for k in ("SIZE", "TYPE", "COUNT")}
    for k, vals in per_field.items():
        if len(vals) != len(fields):
            raise ReaderError(f"{p}: PCD {k} has {len(vals)} entries for the {len(fields)} FIELDS ({' '.join(fields)})")
    count = [_pcd_whole(p, "COUNT", c) for c in per_field["COUNT"]]
    if any(c != 1 for c in count):
        raise ReaderError(f"{p}: PCD fields with COUNT > 1 are not supported ({dict(zip(fields, count, strict=False))})")
    dtypes = []
    for f, t, s in zip(fields, per_field["TYPE"], per_field["SIZE"], strict=True):
        key = (t.upper(), _pcd_whole(p, "SIZE", s))
        if key not in _PCD_TYPES:
            raise ReaderError(f"{p}: PCD field {f}: TYPE {t} SIZE {s} is not a PCD type (F 4/8, I or U 1/2/4/8)")
        dtypes.append((f, _PCD_TYPES[key]))
    for f in ("x", "y", "z"):
        if f not in fields:
            raise ReaderError(f"{p}: PCD has no field {f!r} (fields: {' '.join(fields)})")
    if len(header["POINTS"]) != 1:
        raise ReaderError(f"{p}: PCD POINTS {' '.join(header['POINTS'])!r} is not one whole number")
    n = _pcd_whole(p, "POINTS", header["POINTS"][0])
    if "WIDTH" in header and "HEIGHT" in header:
        w, h = (_pcd_whole(p, k, " ".join(header[k])) for k in ("WIDTH", "HEIGHT"))
        if w * h != n:
            raise ReaderError(f"{p}: PCD WIDTH {w} x HEIGHT {h} is not its POINTS {n}")
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    try:
        if kind == "ascii":
            lines = raw[pos:].decode("ascii").splitlines()
            if n and not any(ln.strip() for ln in lines):
                raise ReaderError(f"{p}: PCD header declares {n} points, but there are no points after the header")
            try:
                arr = np.loadtxt(lines, dtype=np.float64, ndmin=2) if n else np.zeros((0, len(fields)))
            except ValueError:
                raise ReaderError(_pcd_ascii_problem(p, lines, n, len(fields))) from None
            if arr.shape != (n, len(fields)):
                raise ReaderError(f"{p}: PCD says {n} points of {len(fields)} fields, data holds {arr.shape}")
            cols = {f: arr[:, i] for i, f in enumerate(fields)}
        elif kind == "binary":
            dt = np.dtype(dtypes)
            need, have = n * dt.itemsize, len(raw) - pos
            if n and have == 0:
                raise ReaderError(f"{p}: PCD header declares {n} points, but there are no points after the header")
            if have < need:
                raise ReaderError(f"{p}: PCD binary data truncated: {have} bytes for {n} points of {dt.itemsize}")
            if raw[pos + need :].strip():
                # ASCII rows under a DATA binary line (or the wrong POINTS / SIZE) would read as garbage points
                raise ReaderError(f"{p}: PCD binary data is {have} bytes, but {n} points of {dt.itemsize} bytes are "
                                  f"{need}: the data does not match the header (is the DATA line right?)")
            rec = np.frombuffer(raw, dtype=dt, count=n, offset=pos)
            cols = {f: rec[f].astype(np.float64) for f in fields}
        else:
            raise ReaderError(f"{p}: PCD DATA {kind!r} is not supported (ascii or binary)")
    except (ValueError, KeyError) as err:
        raise ReaderError(f"{p}: malformed PCD data: {err}") from err
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    finite = np.isfinite(xyz).all(axis=1)
    with np.errstate(over="ignore", invalid="ignore"):  # a 1e308 squares to inf: judged here
        ok = finite & (np.einsum("ij,ij->i", xyz, xyz) <= PCD_MAX_POINT_RANGE_M**2)
    inten = cols.get("intensity")
    return PcdCloud(xyz[ok], None if inten is None else inten[ok].astype(np.float32), int(n - finite.sum()),
                    int(finite.sum() - ok.sum()))


def _pcd_whole(p: Path, key: str, text: str) -> int:
    """A whole number >= 0 of the PCD header (POINTS, WIDTH, HEIGHT, SIZE, COUNT), or an error naming the line."""
    if not text.isdigit():
        raise ReaderError(f"{p}: PCD {key} {text!r} is not a whole number")
    return int(text)


def _pcd_ascii_problem(p: Path, lines: list[str], n: int, n_fields: int) -> str:
    """The first data row of an ASCII PCD that is not ``n_fields`` numbers, as one line naming it."""
    rows = [ln for ln in lines if ln.strip()]
    for k, ln in enumerate(rows):
        vals = ln.split()
        if len(vals) != n_fields:
            cut = " (the file is cut short)" if k == len(rows) - 1 else ""
            return (f"{p}: PCD ascii point {k + 1} of the {n} the header declares has {len(vals)} of {n_fields} "
                    f"fields{cut}")
        for v in vals:
            try:
                float(v)
            except ValueError:
                return f"{p}: PCD ascii point {k + 1}: {v!r} is not a number"
    return f"{p}: malformed PCD ascii data"


def write_ply(path, points_xyz: np.ndarray, colors_rgb: np.ndarray | None = None) -> Path:
    """Write an ASCII PLY cloud (x y z [red green blue]) that CloudCompare, MeshLab and Open3D read."""
    pts = np.asarray(points_xyz, dtype=np.float64)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    head = ["ply", "format ascii 1.0", f"element vertex {pts.shape[0]}", "property float x", "property float y",
            "property float z"]
    if colors_rgb is not None:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
    head.append("end_header")
    with p.open("w") as fh:
        fh.write("\n".join(head) + "\n")
        if colors_rgb is None:
            np.savetxt(fh, pts, fmt="%.4f")
        else:
            c = np.asarray(colors_rgb, dtype=np.uint8)
            np.savetxt(fh, np.hstack([pts, c.astype(np.float64)]), fmt="%.4f %.4f %.4f %d %d %d")
    return p


# ---------------------------------------------------------------------- calibration JSON (SensorsCalibration)
def _field(doc, path: list[str], where: str):
    cur = doc
    for i, k in enumerate(path):
        if not isinstance(cur, dict) or k not in cur:
            raise ReaderError(f"{where}: missing field {'.'.join(path[: i + 1])}")
        cur = cur[k]
    return cur


class _DuplicateKey(ValueError):
    pass


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    """A JSON object that names a key twice is refused: json keeps the last one silently (a hand edit that added
    ``img_dist_w`` again would change the camera without a word), as the YAML configs refuse it."""
    out: dict = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(f"duplicate key {k!r} in one object")
        out[k] = v
    return out


def _load_json(path) -> tuple[Path, dict]:
    p = _exists(path)
    try:
        doc = json.loads(p.read_text(), object_pairs_hook=_unique_keys)
    except _DuplicateKey as err:
        raise ReaderError(f"{p}: {err}") from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ReaderError(f"{p}: not valid JSON: {err}") from err
    if not isinstance(doc, dict) or len(doc) != 1:
        raise ReaderError(f"{p}: expected one top-level calibration object, got {list(doc) if isinstance(doc, dict) else type(doc).__name__}")
    name = next(iter(doc))
    return p, doc[name]


def _matrix(value, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ReaderError(f"{where}: not a numeric matrix: {err}") from err
    if a.size != int(np.prod(shape)):
        raise ReaderError(f"{where}: expected {'x'.join(map(str, shape))} values, got shape {a.shape}")
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise ReaderError(f"{where}: non-finite value")
    return a


def _intrinsics_json_fields(path, image_size_wh: tuple[int, int] | None) -> dict:
    p, body = _load_json(path)
    where = str(p)
    K = _matrix(_field(body, ["param", "cam_K", "data"], where), (3, 3), f"{where}: param.cam_K.data")
    dist = _vector(_field(body, ["param", "cam_dist", "data"], where), f"{where}: param.cam_dist.data")
    if image_size_wh is None:
        w = _field(body, ["param", "img_dist_w"], where)
        h = _field(body, ["param", "img_dist_h"], where)
        image_size_wh = (_int(w, f"{where}: param.img_dist_w"), _int(h, f"{where}: param.img_dist_h"))
    return {"K": K, "dist": dist, "width_px": image_size_wh[0], "height_px": image_size_wh[1], "model": "pinhole"}


def _vector(value, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ReaderError(f"{where}: not a numeric vector: {err}") from err
    if not np.all(np.isfinite(a)):
        raise ReaderError(f"{where}: non-finite value")
    return a


def _int(value, where: str) -> int:
    try:
        return int(value)
    except (TypeError, ValueError) as err:
        raise ReaderError(f"{where}: expected a whole number of pixels, got {value!r}") from err


def _build_intrinsics(fields: dict, where: str):
    # Compatibility for callers that want the perception object straight from hw (tests of saa_perception.fusion);
    # new code reads plain fields with read_intrinsics_fields and builds CameraIntrinsics itself.
    from saa_perception.fusion import CameraIntrinsics, ProjectionError

    try:
        return CameraIntrinsics(**fields)
    except ProjectionError as err:
        raise ReaderError(f"{where}: {err}") from err


def read_intrinsics_json(path, image_size_wh: tuple[int, int] | None = None):
    """Camera intrinsics from a SensorsCalibration ``*-intrinsic.json`` (param.cam_K, param.cam_dist,
    param.img_dist_w/h). ``image_size_wh`` overrides the size in the file (it must then be given explicitly: the
    shared data's image is 1920x1200 while its JSON says 1080 rows). Compatibility wrapper: see
    :func:`read_intrinsics_fields`."""
    return _build_intrinsics(_intrinsics_json_fields(path, image_size_wh), str(path))


def read_extrinsic_json(path) -> np.ndarray:
    """The 4x4 transform of a SensorsCalibration ``*-extrinsic.json`` (param.sensor_calib.data), validated as a
    rigid transform. For ``<lidar>-to-<camera>-extrinsic.json`` it maps LIDAR points into the camera frame:
    ``T_cam_lidar``."""
    p, body = _load_json(path)
    T = _matrix(_field(body, ["param", "sensor_calib", "data"], str(p)), (4, 4), f"{p}: param.sensor_calib.data")
    try:
        return check_transform(f"{p}: param.sensor_calib", T, atol=1e-4)
    except RecordError as err:
        raise ReaderError(str(err)) from err


# ---------------------------------------------------------------------- intrinsics YAML
def write_intrinsics_yaml(path, intr, rms_px: float | None = None, per_image_rms_px=None, extra: dict | None = None) -> Path:
    """Write intrinsics as YAML: image_width, image_height, camera_matrix, distortion_model,
    distortion_coefficients (OpenCV order), and the calibration's RMS reprojection errors (px)."""
    import yaml

    doc = {
        "image_width": intr.width_px,
        "image_height": intr.height_px,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in intr.K.ravel()]},
        "distortion_model": intr.model,
        "distortion_coefficients": {"rows": 1, "cols": int(intr.dist.size), "data": [float(v) for v in intr.dist]},
    }
    if rms_px is not None:
        doc["rms_reprojection_error_px"] = float(rms_px)
    if per_image_rms_px is not None:
        doc["per_image_rms_px"] = [float(v) for v in per_image_rms_px]
    if extra:
        doc.update(extra)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def _intrinsics_yaml_fields(path) -> dict:
    import yaml

    from hw.config_base import load_yaml

    p = _exists(path)
    try:
        doc = load_yaml(p.read_text())
    except UnicodeDecodeError as err:
        raise ReaderError(f"{p}: not a YAML text file (byte {err.start} is not UTF-8)") from err
    except yaml.YAMLError as err:
        raise ReaderError(f"{p}: not valid YAML: {' '.join(str(err).split())}") from err
    where = str(p)
    if not isinstance(doc, dict):
        raise ReaderError(f"{where}: expected a mapping of intrinsics")
    K = _matrix(_field(doc, ["camera_matrix", "data"], where), (3, 3), f"{where}: camera_matrix.data")
    dist = _vector(_field(doc, ["distortion_coefficients", "data"], where), f"{where}: distortion_coefficients.data")
    return {
        "K": K,
        "dist": dist,
        "width_px": _int(_field(doc, ["image_width"], where), f"{where}: image_width"),
        "height_px": _int(_field(doc, ["image_height"], where), f"{where}: image_height"),
        "model": str(doc.get("distortion_model", "pinhole")),
    }


def read_intrinsics_yaml(path):
    """Read intrinsics written by :func:`write_intrinsics_yaml`. Compatibility wrapper: see
    :func:`read_intrinsics_fields`."""
    return _build_intrinsics(_intrinsics_yaml_fields(path), str(path))


def read_intrinsics_fields(path, image_size_wh: tuple[int, int] | None = None) -> dict:
    """Intrinsics from a ``.json`` (SensorsCalibration) or ``.yaml``/``.yml`` (ours) file as plain values:
    ``{"K": (3, 3) px, "dist": (n,) OpenCV order, "width_px", "height_px", "model": "pinhole" | "fisheye"}``, checked
    for shape and finiteness here; ``saa_perception.fusion.CameraIntrinsics(**fields)`` checks the camera model.
    ``image_size_wh`` replaces the size the file states."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".json":
        return _intrinsics_json_fields(p, image_size_wh)
    if suffix in (".yaml", ".yml"):
        fields = _intrinsics_yaml_fields(p)
        if image_size_wh is not None:
            fields["width_px"], fields["height_px"] = image_size_wh
        return fields
    raise ReaderError(f"{p}: unknown intrinsics format {p.suffix!r} (expected .json or .yaml)")


def read_intrinsics(path, image_size_wh: tuple[int, int] | None = None):
    """Intrinsics from a ``.json`` (SensorsCalibration) or ``.yaml``/``.yml`` (ours) file as a
    ``CameraIntrinsics``. Compatibility wrapper: see :func:`read_intrinsics_fields`."""
    return _build_intrinsics(read_intrinsics_fields(path, image_size_wh), str(path))
