"""The l5kit zarr format at the edge: reading, validating and writing stores.

Nothing downstream knows whether a scene came from the real dataset or from ``lyftprep.synth``.
"""

from lyftprep.io.format import AGENT_DTYPE, FRAME_DTYPE, SCENE_DTYPE, TL_FACE_DTYPE
from lyftprep.io.reader import L5KitStore, open_store
from lyftprep.io.writer import StoreArrays, write_store

__all__ = [
    "AGENT_DTYPE",
    "FRAME_DTYPE",
    "SCENE_DTYPE",
    "TL_FACE_DTYPE",
    "L5KitStore",
    "StoreArrays",
    "open_store",
    "write_store",
]
