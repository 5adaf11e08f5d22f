"""Dexdata: the dataset format (mp4 per camera per episode + one jsonl line per frame) and its tools.

Modules, in the order data flows: ``imagesize`` (the in-memory image size), ``meta`` (dataset metadata),
``writer`` (record episodes), ``index`` (the episode index cache), ``episode`` (parse one jsonl file),
``video`` (encode/decode), ``reader`` (random access), ``transforms`` (training/inference stages),
``stats`` (normalization statistics), ``torch_dataset`` (Dataset + collate), ``validate``, ``info``,
``convert`` (LeRobot v3), ``synthetic`` (procedural episodes for demos and tests), ``cli`` (``dexvla data ...``).
"""

from importlib import import_module
from typing import Any

_EXPORTS = {"DexdataError": "errors", "CameraSpec": "meta", "DatasetMeta": "meta", "VideoSettings": "meta",
            "DexdataReader": "reader", "DexdataWriter": "writer", "ImageSize": "imagesize"}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """Import on first use, so that the transforms and stats load without the video stack (PyAV)."""
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
