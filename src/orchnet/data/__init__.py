"""Dataset formats and the Sequence abstraction."""

from orchnet.data.loader import FORMATS, detect_format, load_sequence
from orchnet.data.native import NativeWriter, write_native, write_sequence
from orchnet.data.records import KITTI_RECORD, POINT_RECORD
from orchnet.data.sequence import Sequence

__all__ = [
    "FORMATS",
    "KITTI_RECORD",
    "POINT_RECORD",
    "NativeWriter",
    "Sequence",
    "detect_format",
    "load_sequence",
    "write_native",
    "write_sequence",
]
