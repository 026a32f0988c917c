"""Synthetic Lyft-style data: a road network, simulated traffic, perception-like agent rows.

``generate_dataset(out_dir, n_scenes, seed, n_frames, density)`` writes ``scenes.zarr`` (l5kit format),
``semantic_map.pb`` (Lyft road-network schema) and ``meta.json``. Modules: :mod:`~lyftprep.synth.roads` (the
network and its signals), :mod:`~lyftprep.synth.mapping` (network → vector map), :mod:`~lyftprep.synth.traffic`
(vehicles, cyclists, parked cars), :mod:`~lyftprep.synth.walkers` (pedestrians), :mod:`~lyftprep.synth.perception`
(what a detector and tracker report), :mod:`~lyftprep.synth.world` (one scene), :mod:`~lyftprep.synth.dataset`.
"""

from lyftprep.synth.dataset import generate_dataset, generate_scenes, network_for_seed

# Bump whenever the generator's output changes for the same arguments: the embedded sample's cache key
# (lyftprep.pipeline.inputs) includes it, so a build regenerates instead of reusing an older sample.
GENERATOR_VERSION = 2

__all__ = ["GENERATOR_VERSION", "generate_dataset", "generate_scenes", "network_for_seed"]
