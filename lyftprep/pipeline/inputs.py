"""Resolve a catalog source to concrete input files (an embedded synthetic dataset is generated on first use)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from lyftprep.errors import CatalogError
from lyftprep.pipeline.config import SourceConfig, SyntheticSpec
from lyftprep.pipeline.fingerprint import digest
from lyftprep.pipeline.publish import publish, read_manifest, staging_dir, write_manifest


@dataclass(frozen=True)
class SourceInputs:
    stores: tuple[str, ...]
    map_pb: str | None
    meta: str | None

    @property
    def store(self) -> str:
        """The first (for most sources the only) store."""
        return self.stores[0]


def _synth_fingerprint(spec: SyntheticSpec) -> str:
    from lyftprep.synth import GENERATOR_VERSION

    return digest("synthetic", GENERATOR_VERSION, spec)


def synthetic_dir(cache: str, spec: SyntheticSpec) -> str:
    return os.path.join(cache, "inputs", f"synthetic-{_synth_fingerprint(spec)}")


def ensure_synthetic(cache: str, spec: SyntheticSpec, log=print) -> str:
    """The folder of the embedded synthetic dataset for ``spec`` (generated and published if missing)."""
    final = synthetic_dir(cache, spec)
    if read_manifest(final) is not None:
        return final
    from lyftprep.synth import generate_dataset

    log(f"generating the embedded synthetic dataset ({spec.scenes} scenes, seed {spec.seed}) into {final}")
    tmp = staging_dir(final)
    kwargs = {"n_scenes": spec.scenes, "seed": spec.seed, "n_frames": spec.frames}
    if spec.density is not None:
        kwargs["density"] = spec.density
    generate_dataset(tmp, **kwargs)
    write_manifest(tmp, "synthetic", _synth_fingerprint(spec), {"scenes": spec.scenes})
    publish(tmp, final)
    return final


def resolve_inputs(cache: str, source: SourceConfig, generate: bool = True, log=print) -> SourceInputs | None:
    """Concrete paths of a source; None for a synthetic source not generated yet when ``generate`` is False."""
    if source.synthetic is not None:
        folder = ensure_synthetic(cache, source.synthetic, log) if generate else synthetic_dir(cache, source.synthetic)
        if not generate and read_manifest(folder) is None:
            return None
        return SourceInputs(
            stores=(os.path.join(folder, "scenes.zarr"),),
            map_pb=os.path.join(folder, "semantic_map.pb"),
            meta=os.path.join(folder, "meta.json"),
        )
    assert source.stores
    for key, value in (("map", source.map), ("meta", source.meta)):
        if value is not None and "://" not in value and not Path(value).is_file():
            raise CatalogError(f"source '{source.name}', key '{key}'", f"no such file: {value}")
    return SourceInputs(stores=source.stores, map_pb=source.map, meta=source.meta)
