"""Deployable networks: a checkpoint's PVNet as TorchScript or ONNX, and running them in a Predictor.

Exported is the **network only** (normalised RGB in, segmentation logits and vector field out, any
image size). The single-object priors, RANSAC voting and the PnP solver stay in the package
(:class:`mvpvnet.Predictor`), which runs an exported network loaded with :func:`load_exported`.

Both formats carry the prediction keys of the checkpoint (``keypoints_3d``, ``K``, ``baseline``,
``min_mask_pixels``, ``image_scale``, ``object_name``, ``model_config``) as JSON: in TorchScript
the extra file ``mvpvnet.json``, in ONNX the model's ``metadata_props["mvpvnet.json"]``.

Input ``image`` (B, 3*views, H, W) float32, ImageNet-normalised (``mvpvnet.nets.pvnet.normalize_rgb``);
outputs ``seg`` (B, views, 2, H, W) and ``vector_field`` (B, views, K, 2, H, W), as ``PVNet``.
"""
from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Tuple

import numpy as np
import torch
from torch import nn

__all__ = ["FORMATS", "RUNTIMES", "ScriptablePVNet", "ExportedNetwork", "export_network", "export_checkpoint",
           "load_exported", "is_exported", "onnx_available", "onnxruntime_network"]

FORMATS = ("torchscript", "onnx")
RUNTIMES = ("torch", "onnxruntime")  # what runs a Predictor's network
META_NAME = "mvpvnet.json"


class ScriptablePVNet(nn.Module):
    """A ``PVNet`` (shared, not copied) whose forward returns a plain (seg, vector_field) tuple, as the
    TorchScript and ONNX exporters want; ``PVNet.forward`` itself is the arithmetic, scripted as is."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        out = self.net(x)
        return out.seg, out.vector_field


class ExportedNetwork(nn.Module):
    """An exported network as the ``Predictor`` expects a PVNet: ``views``, ``num_keypoints``,
    ``backbone_name`` and ``forward(x) -> PVNetOutput``.

    ``module``: a TorchScript module, or None with ``session`` an onnxruntime InferenceSession.
    """

    def __init__(self, module, views: int, num_keypoints: int, backbone_name: str = "exported", session=None,
                 meta: dict | None = None):
        super().__init__()
        self.module = module
        self.session = session
        self.views, self.num_keypoints, self.backbone_name = int(views), int(num_keypoints), backbone_name
        self.meta = dict(meta or {})
        if module is None or not any(True for _ in module.parameters()):
            # the Predictor takes its default device from the parameters
            self.register_parameter("_device_anchor", nn.Parameter(torch.zeros(0), requires_grad=False))

    def forward(self, x: torch.Tensor):
        from ..nets.pvnet import PVNetOutput
        if self.session is not None:
            seg, vf = self.session.run(None, {"image": x.detach().float().cpu().contiguous().numpy()})
            return PVNetOutput(torch.from_numpy(seg).to(x.device), torch.from_numpy(vf).to(x.device))
        seg, vf = self.module(x)
        return PVNetOutput(seg, vf)


def _onnx_bytes(net, opset: int = 17) -> bytes:
    """``net`` (a PVNet, on the CPU) as an ONNX graph with a dynamic batch and image size."""
    import warnings
    x = torch.zeros(1, 3 * net.views, 64, 96)
    dyn = {"image": {0: "batch", 2: "height", 3: "width"}, "seg": {0: "batch", 3: "height", 4: "width"},
           "vector_field": {0: "batch", 4: "height", 5: "width"}}
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(ScriptablePVNet(net), (x,), buf, input_names=["image"], output_names=["seg", "vector_field"],
                          dynamic_axes=dyn, opset_version=opset, dynamo=False)
    return buf.getvalue()


def _session(data: bytes, threads: int | None = None):
    import onnxruntime as ort
    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = int(threads)
    # threads that spin between operations take the cores a busy neighbour needs: both then collapse
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])


def onnxruntime_network(net, threads: int | None = None) -> ExportedNetwork:
    """``net`` (a PVNet; its inference copy is fastest) exported in memory and run by ONNX Runtime on the CPU,
    as a network a ``Predictor`` runs (``Predictor(runtime="onnxruntime")``). ``threads``: ONNX Runtime's
    intra-op threads (None: its default, one per core). ValueError when onnxruntime is not installed."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        raise ValueError("runtime='onnxruntime': needs the optional 'onnxruntime' package "
                         "(pip install 'mvpvnet[onnx]')") from None
    views, k = int(net.views), int(net.num_keypoints)
    data = _onnx_bytes(net.cpu().eval())
    return ExportedNetwork(None, views, k, getattr(net, "backbone_name", "resnet18"), session=_session(data, threads))


def onnx_available() -> bool:
    """The optional ``onnx`` package (export) is installed."""
    try:
        import onnx  # noqa: F401
    except ImportError:
        return False
    return True


def _json_meta(meta: dict) -> str:
    out = {}
    for k, v in meta.items():
        if isinstance(v, np.ndarray):
            v = v.tolist()
        elif isinstance(v, (np.floating, np.integer)):
            v = v.item()
        out[k] = v
    return json.dumps(out)


def export_network(net, path, fmt: str = "torchscript", meta: dict | None = None, opset: int = 17) -> Path:
    """Write ``net`` (a ``PVNet``) as TorchScript (``torch.jit.script``) or ONNX with a dynamic batch
    and image size, with ``meta`` (JSON-able prediction keys) inside. Returns the path.

    The file is made in memory and written through a temporary file in the same folder, then renamed:
    a failed write (a full disk, a read-only folder) raises OSError and leaves no partial file; any path
    the operating system takes works (torch's and ONNX's writers take a UTF-8 name)."""
    from ..io.files import atomic_write_bytes
    if fmt not in FORMATS:
        raise ValueError(f"fmt: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        blocker = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
        why = f"{blocker} is a file" if blocker is not None else exc.strerror
        raise ValueError(f"path: cannot make the folder {path.parent} ({why})") from None
    wrapped = ScriptablePVNet(net.cpu().eval()).eval()
    meta = dict(meta or {}, views=int(net.views), num_keypoints=int(net.num_keypoints),
                backbone=getattr(net, "backbone_name", "resnet18"), format=fmt)
    text = _json_meta(meta)
    buf = io.BytesIO()
    if fmt == "torchscript":
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            scripted = torch.jit.script(wrapped)
            torch.jit.save(scripted, buf, _extra_files={META_NAME: text})
        atomic_write_bytes(path, buf.getvalue())
        return path
    if not onnx_available():
        raise ValueError("fmt='onnx': needs the optional 'onnx' package (pip install 'mvpvnet[onnx]')")
    import onnx
    model = onnx.load_model_from_string(_onnx_bytes(wrapped.net, opset))
    entry = model.metadata_props.add()
    entry.key, entry.value = META_NAME, text
    atomic_write_bytes(path, model.SerializeToString())
    return path


def export_checkpoint(checkpoint, out, fmt: str = "torchscript", opset: int = 17) -> Path:
    """``mvpvnet-export``: the network of a training checkpoint -> ``out`` (see :func:`export_network`)."""
    from .. import checkpoint as ckpt
    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise ValueError(f"checkpoint: no such file {checkpoint}")
    try:
        ck = ckpt.load(checkpoint, require=ckpt.PREDICTION_KEYS)
    except Exception as e:  # noqa: BLE001 - any unreadable file is a user error here
        raise ValueError(f"checkpoint: {checkpoint} is not an mvpvnet checkpoint ({str(e).splitlines()[0][:120]})") \
            from None
    net = ckpt.build_net(ck)
    meta = {k: ck[k] for k in ckpt.META_KEYS if k in ck}
    meta["model_config"] = dict(ck["model_config"])
    return export_network(net, out, fmt, meta, opset)


def is_exported(path) -> bool:
    """A file written by :func:`export_network` (ONNX by suffix, TorchScript by its mvpvnet.json)."""
    path = Path(path)
    if path.suffix.lower() == ".onnx":
        return True
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as z:
        return any(n.endswith("extra/" + META_NAME) for n in z.namelist())


def load_exported(path, device=None) -> tuple[ExportedNetwork, dict]:
    """(network usable by ``Predictor``, meta dict with numpy arrays) of an exported file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such exported network")
    if path.suffix.lower() == ".onnx":
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            raise ValueError(f"{path}: running an ONNX network needs the 'onnxruntime' package") from None
        import onnx
        data = path.read_bytes()  # through bytes: the readers take a UTF-8 name
        model = onnx.load_model_from_string(data)
        props = {p.key: p.value for p in model.metadata_props}
        if META_NAME not in props:
            raise ValueError(f"{path}: an ONNX file without mvpvnet metadata (not written by mvpvnet-export)")
        meta = json.loads(props[META_NAME])
        session = _session(data)
        net = ExportedNetwork(None, meta["views"], meta["num_keypoints"], meta.get("backbone", "exported"),
                              session=session, meta=meta)
    else:
        extra = {META_NAME: ""}
        import warnings
        data = io.BytesIO(path.read_bytes())  # through bytes: torch.jit.load takes a UTF-8 name
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                module = torch.jit.load(data, map_location=device or "cpu", _extra_files=extra)
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{path}: not a TorchScript network ({str(e).splitlines()[0][:120]})") from None
        if not extra[META_NAME]:
            raise ValueError(f"{path}: a TorchScript file without mvpvnet metadata (not written by mvpvnet-export)")
        meta = json.loads(extra[META_NAME])
        net = ExportedNetwork(module, meta["views"], meta["num_keypoints"], meta.get("backbone", "exported"),
                              meta=meta)
    from ..checkpoint import check_fields
    check_fields(meta, f"{path}: metadata")
    for k in ("keypoints_3d", "K"):
        if meta.get(k) is not None:
            meta[k] = np.asarray(meta[k], np.float64)
    return net.eval(), meta
