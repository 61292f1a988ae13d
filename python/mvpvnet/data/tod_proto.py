"""TOD label messages (protobuf text format, proto2) built in code: no ``protoc`` step.

Messages (docs/tod-format.md): Transform, Camera, KeyPoint, Target, KeyTargets (NNNNNN_{L,R}.pbtxt)
and DataParams (data_params.pbtxt). ``parse_key_targets`` / ``parse_data_params`` read text files;
``format_key_targets`` / ``format_data_params`` write them (the synthetic generator uses these).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, text_format

try:  # protobuf >= 4.21
    from google.protobuf.message_factory import GetMessageClass as _get_class
except ImportError:  # pragma: no cover - older protobuf
    from google.protobuf import message_factory as _mf

    def _get_class(desc):
        return _mf.MessageFactory().GetPrototype(desc)


__all__ = ["Camera", "KeyPoint", "Target", "DataParams", "parse_key_targets", "parse_data_params",
           "format_key_targets", "format_data_params", "LabelError"]

_F = descriptor_pb2.FieldDescriptorProto
_FLOAT, _INT32, _BOOL, _MSG = _F.TYPE_FLOAT, _F.TYPE_INT32, _F.TYPE_BOOL, _F.TYPE_MESSAGE
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED

# (message, [(field, number, type, label, type_name, default)])
_SCHEMA = [
    ("Transform", [("element", 1, _FLOAT, _REP, None, None)]),
    ("Camera", [("fx", 1, _FLOAT, _OPT, None, None), ("fy", 2, _FLOAT, _OPT, None, None),
                ("cx", 3, _FLOAT, _OPT, None, None), ("cy", 4, _FLOAT, _OPT, None, None),
                ("baseline", 5, _FLOAT, _OPT, None, None), ("resx", 6, _FLOAT, _OPT, None, None),
                ("resy", 7, _FLOAT, _OPT, None, None)]),
    ("KeyPoint", [("u", 1, _FLOAT, _OPT, None, None), ("v", 2, _FLOAT, _OPT, None, None),
                  ("x", 3, _FLOAT, _OPT, None, None), ("y", 4, _FLOAT, _OPT, None, None),
                  ("z", 5, _FLOAT, _OPT, None, None), ("visible", 6, _FLOAT, _OPT, None, "1.0")]),
    ("Target", [("transform", 1, _MSG, _OPT, ".tod.Transform", None),
                ("camera", 2, _MSG, _OPT, ".tod.Camera", None),
                ("keypoints", 3, _MSG, _REP, ".tod.KeyPoint", None)]),
    ("KeyTargets", [("kp_target", 1, _MSG, _OPT, ".tod.Target", None),
                    ("proj_targets", 2, _MSG, _REP, ".tod.Target", None),
                    ("mirrored", 3, _BOOL, _OPT, None, "false")]),
    ("DataParams", [("resx", 1, _INT32, _OPT, None, None), ("resy", 2, _INT32, _OPT, None, None),
                    ("num_kp", 3, _INT32, _OPT, None, None),
                    ("camera", 4, _MSG, _OPT, ".tod.Camera", None)]),
]


def _build_classes():
    fdp = descriptor_pb2.FileDescriptorProto(name="mvpvnet_tod.proto", package="tod", syntax="proto2")
    for msg_name, fields in _SCHEMA:
        msg = fdp.message_type.add(name=msg_name)
        for name, number, ftype, label, type_name, default in fields:
            f = msg.field.add(name=name, number=number, type=ftype, label=label)
            if type_name:
                f.type_name = type_name
            if default is not None:
                f.default_value = default
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return {name: _get_class(pool.FindMessageTypeByName(f"tod.{name}")) for name, _ in _SCHEMA}


_CLASSES = _build_classes()


class LabelError(ValueError):
    """A label file that cannot be parsed or lacks a required field (message names the path)."""


@dataclass(frozen=True)
class Camera:
    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    resx: float
    resy: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class KeyPoint:
    u: float
    v: float
    x: float
    y: float
    z: float
    visible: float = 1.0

    @property
    def labelled(self) -> bool:
        return not (self.u == -1 and self.v == -1)


@dataclass(frozen=True)
class Target:
    """One image's label: camera <- world transform (4x4), camera, keypoints."""
    transform: np.ndarray
    camera: Camera
    keypoints: list = field(default_factory=list)
    mirrored: bool = False


@dataclass(frozen=True)
class DataParams:
    resx: int
    resy: int
    num_kp: int
    camera: Camera


def _read_text(path, message_name):
    try:
        with open(path, "r", encoding="utf-8") as fh:
            text = fh.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise LabelError(f"{path}: cannot read ({exc})") from exc
    msg = _CLASSES[message_name]()
    try:
        text_format.Parse(text, msg)
    except text_format.ParseError as exc:
        raise LabelError(f"{path}: not a valid {message_name} ({exc})") from exc
    return msg


def _camera(msg, path) -> Camera:
    for name in ("fx", "fy", "cx", "cy"):
        if not msg.HasField(name):
            raise LabelError(f"{path}: camera.{name} missing")
    return Camera(msg.fx, msg.fy, msg.cx, msg.cy, msg.baseline, msg.resx, msg.resy)


def parse_key_targets(path) -> Target:
    """Read NNNNNN_{L,R}.pbtxt -> its ``kp_target`` as a :class:`Target`. Raises LabelError."""
    msg = _read_text(path, "KeyTargets")
    if not msg.HasField("kp_target"):
        raise LabelError(f"{path}: kp_target missing")
    tgt = msg.kp_target
    if not tgt.HasField("camera"):
        raise LabelError(f"{path}: kp_target.camera missing")
    elems = list(tgt.transform.element)
    if len(elems) != 16:
        raise LabelError(f"{path}: kp_target.transform has {len(elems)} elements, expected 16")
    kps = [KeyPoint(k.u, k.v, k.x, k.y, k.z, k.visible) for k in tgt.keypoints]
    return Target(np.array(elems, np.float64).reshape(4, 4), _camera(tgt.camera, path), kps, bool(msg.mirrored))


def parse_data_params(path) -> DataParams:
    """Read data_params.pbtxt. Raises LabelError."""
    msg = _read_text(path, "DataParams")
    if not msg.HasField("camera"):
        raise LabelError(f"{path}: camera missing")
    return DataParams(msg.resx, msg.resy, msg.num_kp, _camera(msg.camera, path))


def _fill_camera(dst, cam: Camera):
    for name in ("fx", "fy", "cx", "cy", "baseline", "resx", "resy"):
        setattr(dst, name, float(getattr(cam, name)))


def format_key_targets(target: Target) -> str:
    """Text of a KeyTargets message with ``target`` as kp_target."""
    msg = _CLASSES["KeyTargets"]()
    kt = msg.kp_target
    kt.transform.element.extend(float(x) for x in np.asarray(target.transform, np.float64).reshape(16))
    _fill_camera(kt.camera, target.camera)
    for k in target.keypoints:
        kp = kt.keypoints.add()
        kp.u, kp.v, kp.x, kp.y, kp.z, kp.visible = (float(k.u), float(k.v), float(k.x), float(k.y),
                                                    float(k.z), float(k.visible))
    if target.mirrored:
        msg.mirrored = True
    return text_format.MessageToString(msg)


def format_data_params(params: DataParams) -> str:
    msg = _CLASSES["DataParams"]()
    msg.resx, msg.resy, msg.num_kp = int(params.resx), int(params.resy), int(params.num_kp)
    _fill_camera(msg.camera, params.camera)
    return text_format.MessageToString(msg)
