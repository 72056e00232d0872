"""The dataset folder: manifest, part files, and the numpy API over them."""

from bcsac.datasets.api import SegmentArrays, load_segments, read_table
from bcsac.datasets.io import IngestInfo, read_manifest

__all__ = ["IngestInfo", "SegmentArrays", "load_segments", "read_table", "read_manifest"]
