"""The semantic map: Lyft ``semantic_map.pb`` (road-network protobuf) → vector map → global raster → crops.

- :func:`read_meta`, :func:`read_semantic_map`, :func:`write_semantic_map` (``reader``/``writer``; schema in
  ``proto``, geodesy in ``geo``), :class:`VectorMap` (``vector``);
- ``draw``: l5kit's semantic drawing (and a direct per-frame renderer); ``lights``: light groups and the
  per-frame light state; ``raster``: the global raster, built once and cached as zarr; ``crop``:
  :class:`~lyftprep.maps.crop.MapRaster`, per-frame crops; ``dense``: a synthetic map of the real map's size.
"""

from lyftprep.maps.reader import read_meta, read_semantic_map
from lyftprep.maps.vector import Crosswalk, Lane, TrafficLight, TrafficLightFace, VectorMap
from lyftprep.maps.writer import write_semantic_map

__all__ = [
    "Crosswalk",
    "Lane",
    "TrafficLight",
    "TrafficLightFace",
    "VectorMap",
    "read_meta",
    "read_semantic_map",
    "write_semantic_map",
]
