"""lyftprep: convert Lyft-style (l5kit) zarr scenes once into compact, queryable shards.

One-way data flow: raw zarr (``lyftprep.io``) → scene tables (``lyftprep.scene``) → identities per noise
setting (``lyftprep.tracking``) → features (``lyftprep.features``, ``lyftprep.maps``) → shards and catalog
(``lyftprep.pipeline``, ``lyftprep.catalog``) → tensors (``lyftprep.torch``).
"""

__version__ = "0.1.0"
