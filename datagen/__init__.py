"""datagen: synthesise cloth-flattening datasets (zarr segments + manifest) and read them back.

Importing the package stays light: only the reader (``datagen.store``: numpy + zarr) is loaded, because the
world models read datasets through it. ``generate`` and ``DatagenConfig`` load on first use. Format and
conventions: docs/dataset.md.
"""

from datagen.store import (
    FORMAT_VERSION,
    CorruptSegmentError,
    Dataset,
    DatasetError,
    EpisodeInfo,
    FormatVersionError,
    MissingSegmentError,
    open_dataset,
)

__all__ = [
    "FORMAT_VERSION",
    "CorruptSegmentError",
    "Dataset",
    "DatasetError",
    "DatagenConfig",
    "EpisodeInfo",
    "FormatVersionError",
    "MissingSegmentError",
    "generate",
    "open_dataset",
]


def __getattr__(name):
    if name == "generate":
        from datagen.runner import generate

        return generate
    if name == "DatagenConfig":
        from datagen.config import DatagenConfig

        return DatagenConfig
    raise AttributeError(f"module 'datagen' has no attribute {name!r}")
