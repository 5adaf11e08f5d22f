"""Dexdata: the dataset format (mp4 per camera per episode + one jsonl line per frame) and its tools.

Modules, in the order data flows: ``meta`` (dataset metadata), ``writer`` (record episodes),
``index`` (the episode index cache), ``episode`` (parse one jsonl file), ``video`` (encode/decode),
``reader`` (random access), ``transforms`` (training/inference stages), ``stats`` (normalization
statistics), ``torch_dataset`` (Dataset + collate), ``validate``, ``info``, ``convert`` (LeRobot v3),
``synthetic`` (procedural episodes for demos and tests), ``cli`` (``dexvla data ...``).
"""

from .errors import DexdataError
from .meta import CameraSpec, DatasetMeta, VideoSettings
from .reader import DexdataReader
from .writer import DexdataWriter

__all__ = ["CameraSpec", "DatasetMeta", "DexdataError", "DexdataReader", "DexdataWriter", "VideoSettings"]
