"""The calibration file: where the simulation's world, the robot base, the camera and the
end effector are relative to each other.

A YAML (``.yaml``/``.yml``) or JSON (``.json``) file::

    version: 1
    frames:
      base_from_world:      # the simulation's world frame in robot-base coordinates
        translation: [0.35, -0.60, -0.02]
        rotation: {rpy_deg: [0, 0, 90]}
      base_from_camera:     # eye-to-hand calibration (`legion deploy calibrate` writes it)
        translation: [0.9, 0.1, 0.8]
        rotation: {quaternion_wxyz: [0.0, 0.92, 0.38, 0.0]}
      ee_from_hand:         # the simulation's hand point in the robot's end-effector frame
        translation: [0, 0, 0.02]
      camera_offset:        # a correction applied to camera measurements (camera frame)
        translation: [0, 0, 0.004]
    objects:                # per detected object: the object's frame in its tag's frame
      obj1: {translation: [0, 0, -0.02]}

Every transform has ``translation`` (metres, default zeros) and ``rotation`` (default the
identity), one of ``quaternion_wxyz``, ``matrix`` (3×3, rows) or ``rpy_deg`` (roll, pitch,
yaw in degrees, ``Rz·Ry·Rx``). Matrices must be orthonormal with det = +1 and quaternions of
unit norm (to 1e-6); errors name the file and the field.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from legion.deploy.transforms import (
    ORTHONORMAL_TOL,
    QUATERNION_TOL,
    RigidFit,
    RigidTransform,
    RotationError,
    check_rotation,
    quat_to_matrix,
    rpy_to_matrix,
)
from legion.errors import LegionError

CALIBRATION_VERSION = 1
#: The frames a calibration file may hold; the first two are required.
FRAMES = ("base_from_world", "base_from_camera", "ee_from_hand", "camera_offset")
REQUIRED_FRAMES = ("base_from_world", "base_from_camera")
TOP_LEVEL = ("version", "frames", "objects", "fit", "note")


@dataclass(frozen=True)
class Calibration:
    """All the rigid transforms between the frames of a deployment."""

    base_from_world: RigidTransform
    base_from_camera: RigidTransform
    ee_from_hand: RigidTransform = field(default_factory=RigidTransform.identity)
    camera_offset: RigidTransform = field(default_factory=RigidTransform.identity)
    #: Per object label, the object's frame in the frame of the tag that marks it.
    tag_from_object: dict[str, RigidTransform] = field(default_factory=dict)
    #: Free-form provenance (the fit's residuals, a note); written back unchanged.
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def world_from_base(self) -> RigidTransform:
        return self.base_from_world.inverse()

    @property
    def base_from_camera_corrected(self) -> RigidTransform:
        """``base_from_camera @ camera_offset``: what maps raw camera measurements to base."""
        return self.base_from_camera @ self.camera_offset

    def replace(self, **changes: Any) -> Calibration:
        from dataclasses import replace

        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"version": CALIBRATION_VERSION, "frames": {}}
        for name in FRAMES:
            out["frames"][name] = getattr(self, name).to_dict()
        if self.tag_from_object:
            out["objects"] = {k: v.to_dict() for k, v in self.tag_from_object.items()}
        for k in ("fit", "note"):
            if k in self.meta:
                out[k] = self.meta[k]
        return out

    def save(self, path: str | Path) -> Path:
        """Write YAML, or JSON when ``path`` ends in ``.json``."""
        path = Path(path)
        data = self.to_dict()
        if path.suffix == ".json":
            text = json.dumps(data, indent=2) + "\n"
        else:
            import yaml

            text = "# LEGION deployment calibration (see docs/deploy.md)\n" + yaml.safe_dump(
                data, sort_keys=False, default_flow_style=None
            )
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, "utf-8")
        except OSError as err:
            raise LegionError(f"cannot write calibration file {path}: {err.strerror}") from None
        return path


# --------------------------------------------------------------------------- parsing


def _numbers(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise LegionError(f"{where}: must be numbers of shape {shape}, got {value!r}") from None
    if arr.shape != shape:
        raise LegionError(f"{where}: must have shape {shape}, got {arr.shape} ({value!r})")
    if not np.isfinite(arr).all():
        raise LegionError(f"{where}: contains NaN or inf")
    return arr


def parse_transform(entry: Any, source: str, name: str) -> RigidTransform:
    """A transform from its file form (see the module docstring). Errors read
    ``SOURCE: field 'NAME.rotation.matrix': ...``."""

    def where(sub: str = "") -> str:
        return f"{source}: field '{name}{sub}'"

    if not isinstance(entry, dict):
        raise LegionError(f"{where()}: must be a table with 'translation' and 'rotation'")
    bad = set(entry) - {"translation", "rotation"}
    if bad:
        raise LegionError(
            f"{where()}: unknown field(s) {sorted(bad)}; valid: 'translation', 'rotation'"
        )
    t = _numbers(entry.get("translation", [0, 0, 0]), (3,), where(".translation"))
    rot = entry.get("rotation")
    if rot is None:
        r = np.eye(3)
    elif not isinstance(rot, dict) or len(rot) != 1:
        raise LegionError(
            f"{where('.rotation')}: must have exactly one of 'quaternion_wxyz', 'matrix', 'rpy_deg'"
        )
    else:
        ((kind, value),) = rot.items()
        kwhere = where(f".rotation.{kind}")
        if kind == "quaternion_wxyz":
            q = _numbers(value, (4,), kwhere)
            norm = float(np.linalg.norm(q))
            if abs(norm - 1.0) > QUATERNION_TOL:
                raise LegionError(
                    f"{kwhere}: quaternion norm is {norm:.9g}, not 1 (tolerance "
                    f"{QUATERNION_TOL:g}); write it with full precision or use 'rpy_deg'"
                )
            r = quat_to_matrix(q)
        elif kind == "matrix":
            m = _numbers(value, (3, 3), kwhere)
            try:
                r = check_rotation(m, ORTHONORMAL_TOL, "the matrix")
            except RotationError as err:
                raise LegionError(f"{kwhere}: {err}") from None
        elif kind == "rpy_deg":
            r = rpy_to_matrix(*np.deg2rad(_numbers(value, (3,), kwhere)))
        else:
            raise LegionError(
                f"{where('.rotation')}: unknown rotation form {kind!r}; valid: "
                "'quaternion_wxyz', 'matrix', 'rpy_deg'"
            )
    return RigidTransform(r, t)


def _load_mapping(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text("utf-8")
    except OSError as err:
        raise LegionError(f"cannot read {path}: {err.strerror}") from None
    if path.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise LegionError(f"{path}:{err.lineno}: not valid JSON: {err.msg}") from None
    else:
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            raise LegionError(
                f"{path}:{mark.line + 1 if mark else 1}: not valid YAML: {err}"
            ) from None
    if not isinstance(data, dict):
        raise LegionError(f"{path}: the top level must be a table")
    return data


def parse_calibration(data: dict[str, Any], source: str = "<calibration>") -> Calibration:
    bad = set(data) - set(TOP_LEVEL)
    if bad:
        raise LegionError(
            f"{source}: unknown top-level field(s) {sorted(bad)}; valid: {', '.join(TOP_LEVEL)}"
        )
    version = data.get("version", CALIBRATION_VERSION)
    if version != CALIBRATION_VERSION:
        raise LegionError(
            f"{source}: field 'version' is {version!r}; this LEGION reads version "
            f"{CALIBRATION_VERSION}"
        )
    frames = data.get("frames")
    if not isinstance(frames, dict):
        raise LegionError(f"{source}: field 'frames' must be a table of transforms")
    unknown = set(frames) - set(FRAMES)
    if unknown:
        raise LegionError(
            f"{source}: field 'frames' has unknown frame(s) {sorted(unknown)}; valid: "
            f"{', '.join(FRAMES)}"
        )
    missing = [f for f in REQUIRED_FRAMES if f not in frames]
    if missing:
        raise LegionError(f"{source}: field 'frames' lacks required frame(s) {missing}")
    parsed = {
        name: parse_transform(frames[name], source, f"frames.{name}")
        for name in FRAMES
        if name in frames
    }
    objects = data.get("objects") or {}
    if not isinstance(objects, dict):
        raise LegionError(f"{source}: field 'objects' must be a table of label → transform")
    tags = {
        str(label): parse_transform(entry, source, f"objects.{label}")
        for label, entry in objects.items()
    }
    meta = {k: data[k] for k in ("fit", "note") if k in data}
    return Calibration(**parsed, tag_from_object=tags, meta=meta)


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration file (YAML or JSON)."""
    path = Path(path)
    return parse_calibration(_load_mapping(path), str(path))


# --------------------------------------------------------------------------- point pairs


def load_point_pairs(path: str | Path, frame_a: str, frame_b: str) -> tuple[np.ndarray, np.ndarray]:
    """Paired measurements of the same points in two frames, ``(points_a, points_b)``.

    CSV with a header ``{a}_x,{a}_y,{a}_z,{b}_x,{b}_y,{b}_z`` (extra columns ignored), or JSON
    ``{"pairs": [{"{a}": [x, y, z], "{b}": [x, y, z]}, ...]}``.
    """
    path = Path(path)
    try:
        text = path.read_text("utf-8")
    except OSError as err:
        raise LegionError(f"cannot read point pairs {path}: {err.strerror}") from None
    a_rows: list[list[float]] = []
    b_rows: list[list[float]] = []
    if path.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise LegionError(f"{path}:{err.lineno}: not valid JSON: {err.msg}") from None
        pairs = data.get("pairs") if isinstance(data, dict) else None
        if not isinstance(pairs, list):
            raise LegionError(f"{path}: field 'pairs' must be a list of point pairs")
        for i, p in enumerate(pairs):
            if not isinstance(p, dict) or frame_a not in p or frame_b not in p:
                raise LegionError(f"{path}: pairs[{i}] must have fields {frame_a!r}, {frame_b!r}")
            a_rows.append(list(_numbers(p[frame_a], (3,), f"{path}: pairs[{i}].{frame_a}")))
            b_rows.append(list(_numbers(p[frame_b], (3,), f"{path}: pairs[{i}].{frame_b}")))
    else:
        reader = csv.DictReader(io.StringIO(text))
        cols = [f"{f}_{c}" for f in (frame_a, frame_b) for c in "xyz"]
        missing = [c for c in cols if c not in (reader.fieldnames or [])]
        if missing:
            raise LegionError(
                f"{path}:1: the CSV header lacks column(s) {missing}; expected {','.join(cols)}"
            )
        for line, row in enumerate(reader, start=2):
            try:
                vals = [float(row[c]) for c in cols]
            except (TypeError, ValueError):
                raise LegionError(f"{path}:{line}: not six numbers: {row}") from None
            if not np.isfinite(vals).all():
                raise LegionError(f"{path}:{line}: contains NaN or inf")
            a_rows.append(vals[:3])
            b_rows.append(vals[3:])
    if len(a_rows) < 3:
        raise LegionError(f"{path}: {len(a_rows)} point pair(s); a rigid fit needs at least 3")
    return np.array(a_rows), np.array(b_rows)


def write_point_pairs(
    path: str | Path, frame_a: str, points_a: np.ndarray, frame_b: str, points_b: np.ndarray
) -> Path:
    """Write pairs as CSV in the format :func:`load_point_pairs` reads."""
    path = Path(path)
    cols = [f"{f}_{c}" for f in (frame_a, frame_b) for c in "xyz"]
    lines = [",".join(cols)]
    for a, b in zip(np.asarray(points_a), np.asarray(points_b)):
        lines.append(",".join(f"{v:.6f}" for v in (*a, *b)))
    path.write_text("\n".join(lines) + "\n", "utf-8")
    return path


def fit_summary(fit: RigidFit) -> dict[str, Any]:
    """What a calibration file records about the fit that produced a frame."""
    return {
        "pairs": int(len(fit.residuals)),
        "rms_m": round(fit.rms, 6),
        "max_m": round(fit.max, 6),
    }
