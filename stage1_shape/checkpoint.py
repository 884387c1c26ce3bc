"""Saving and loading the stage-1 shape model (``<artifact>/model.pt``) and the driver's resumable state.

``model.pt`` is a plain dict ``{"kwargs": ShapeModel constructor arguments, "state_dict": ..., "meta":
{crop_size, box_enlarge, n_samples, ...}}`` (no pickled classes: loaded with ``weights_only=True``).
Every write goes to a temporary file in the same folder and is renamed with ``os.replace``, so a reader
(or a resumed run after a kill) never sees a half-written file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from neurocs.utils.atomic import atomic_torch_save  # the one home of atomic writes (re-exported)
from neurocs.utils.errors import DamagedFileError
from stage1_shape.model import ShapeModel

__all__ = ["model_kwargs", "build_shape_model", "save_shape_model", "load_shape_model", "atomic_torch_save",
           "FORMAT_VERSION"]

FORMAT_VERSION = 1


def model_kwargs(model: ShapeModel) -> dict[str, Any]:
    """The constructor arguments that rebuild ``model``'s architecture (read back from the module, so
    they cannot drift from what was built). grid_init_std only affects initialization: not needed."""
    if hasattr(model, "init_kwargs"):                     # if the model ever records them itself
        return dict(model.init_kwargs)
    linears = [m for m in model.density_mlp if isinstance(m, nn.Linear)]
    enc_w = 32
    if model.encoder.features is not None:
        enc_w = int(model.encoder.features[0].out_channels)
    return {
        "levels": list(model.levels), "feat_dim": int(model.feat_dim), "num_bases": int(model.num_bases),
        "hidden": int(linears[0].out_features), "crop_size": int(model.crop_size), "deform": model.deform,
        "density_activation": model.density_activation, "mlp_layers": len(linears) - 1,
        "encoder_width": enc_w,
        **({"interp": model.interp} if hasattr(model, "interp") else {}),
        **({"kernels": model.kernels} if hasattr(model, "kernels") else {}),
    }


def build_shape_model(kwargs: dict[str, Any]) -> ShapeModel:
    kw = dict(kwargs)
    kw["levels"] = tuple(kw["levels"])
    return ShapeModel(**kw)


def save_shape_model(path, model: ShapeModel, meta: dict) -> None:
    """Write ``{"kwargs", "state_dict", "meta", "format_version"}`` atomically (tensors moved to CPU)."""
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    atomic_torch_save({"format_version": FORMAT_VERSION, "kwargs": model_kwargs(model), "state_dict": state,
                       "meta": dict(meta)}, path)


def load_shape_model(path, device="cpu") -> tuple[ShapeModel, dict]:
    """Load a model written by :func:`save_shape_model`; returns (model in eval mode on device, meta)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: stage-1 model file not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the file name
        raise DamagedFileError(f"{path}: not a readable stage-1 model file ({str(e).splitlines()[0] if str(e) else e}); "
                               f"make it again with `neurocs-pipeline run --stages 1 --force`") from None
    if not isinstance(blob, dict) or not {"kwargs", "state_dict", "meta"} <= set(blob):
        raise RuntimeError(f"{path}: not a stage-1 model file (expected keys kwargs, state_dict, meta)")
    if blob.get("format_version", FORMAT_VERSION) != FORMAT_VERSION:
        raise RuntimeError(f"{path}: model format version {blob.get('format_version')}, "
                           f"this code reads {FORMAT_VERSION}")
    model = build_shape_model(blob["kwargs"])
    try:
        model.load_state_dict(blob["state_dict"], strict=True)
    except RuntimeError as e:
        raise RuntimeError(f"{path}: state_dict does not match the recorded architecture: {e}") from None
    return model.to(device).eval(), dict(blob["meta"])
