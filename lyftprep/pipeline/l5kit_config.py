"""An l5kit training config (``config.yaml``) mapped onto the catalog's ``features:``.

Only what has one meaning in both is mapped (raster size, pixel size, ego centre, history/future frames, step
time, filter threshold, ego history); anything whose l5kit value lyftprep cannot reproduce is refused with the
key at fault rather than silently dropped, because a model trained on other rasters than the config states
would score differently for no visible reason.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from lyftprep.errors import CatalogError
from lyftprep.features.config import FeatureParams

SEMANTIC_MAP_TYPES = ("py_semantic", "semantic_debug")  # l5kit's semantic rasterisers: lyftprep's map raster
FRAME_TIME_S = 0.1  # the Lyft data's frame interval (10 Hz): l5kit's step_time above it skips frames
CELL_PX = FeatureParams().cell_px  # raster pixels per output cell, kept from lyftprep's defaults (4)


def _get(doc: dict, path: str, where: str) -> Any:
    node: Any = doc
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            raise CatalogError(f"l5kit config '{where}', key '{path}'", "missing")
        node = node[part]
    return node


def _pair(doc: dict, path: str, where: str, kind: type) -> tuple:
    value = _get(doc, path, where)
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise CatalogError(f"l5kit config '{where}', key '{path}'", f"expected two numbers, got {value!r}")
    try:
        return tuple(kind(v) for v in value)
    except (TypeError, ValueError):
        raise CatalogError(f"l5kit config '{where}', key '{path}'", f"expected two numbers, got {value!r}") from None


def features_from_l5kit(doc: dict, where: str = "config.yaml") -> dict:
    """``features:`` keys for an l5kit config's ``raster_params`` / ``model_params`` (a CatalogError naming the
    key for what has no lyftprep equivalent)."""

    def refuse(key: str, problem: str) -> CatalogError:
        return CatalogError(f"l5kit config '{where}', key '{key}'", problem)

    if not isinstance(doc, dict):
        raise CatalogError(f"l5kit config '{where}'", "not a mapping of l5kit config sections")
    map_type = _get(doc, "raster_params.map_type", where)
    if map_type not in SEMANTIC_MAP_TYPES:
        kind = "satellite (aerial) maps" if "satellite" in str(map_type) else f"map type {map_type!r}"
        raise refuse("raster_params.map_type", f"{kind}: lyftprep renders the semantic map only (py_semantic)")
    arch = str(doc.get("model_params", {}).get("model_architecture", ""))
    if "vector" in arch.lower():
        raise refuse("model_params.model_architecture", f"{arch!r} is a vectorised model: lyftprep builds rasters")
    if not isinstance(doc.get("model_params"), dict) or "history_num_frames" not in doc["model_params"]:
        raise refuse(
            "model_params.history_num_frames",
            "missing: a vectorised model's config (history_num_frames_ego/_agents only) has no raster equivalent",
        )
    if doc["raster_params"].get("set_origin_to_bottom", True) is not True:
        raise refuse("raster_params.set_origin_to_bottom", "false (pre-1.1 flipped rasters): lyftprep draws true")
    if doc["raster_params"].get("disable_traffic_light_faces", False) is not False:
        raise refuse("raster_params.disable_traffic_light_faces", "true: lyftprep always draws the lights")
    w, h = _pair(doc, "raster_params.raster_size", where, int)
    if w != h or w % CELL_PX:
        raise refuse(
            "raster_params.raster_size",
            f"[{w}, {h}]: lyftprep's output grid is square, of {CELL_PX}-pixel cells; give a square raster whose "
            f"side is a multiple of {CELL_PX}",
        )
    px, py = _pair(doc, "raster_params.pixel_size", where, float)
    if px != py or px <= 0:
        raise refuse("raster_params.pixel_size", f"[{px}, {py}]: lyftprep's pixels are square (one positive size)")
    ego = _pair(doc, "raster_params.ego_center", where, float)
    history = _get(doc, "model_params.history_num_frames", where)
    future = _get(doc, "model_params.future_num_frames", where)
    for key, value in (("history_num_frames", history), ("future_num_frames", future)):
        if isinstance(value, bool) or not isinstance(value, int) or value < (0 if key.startswith("h") else 1):
            raise refuse(f"model_params.{key}", f"expected a {'non-negative' if key[0] == 'h' else 'positive'} "
                         f"integer, got {value!r}")  # fmt: skip
    step = float(_get(doc, "model_params.step_time", where))
    if abs(step - FRAME_TIME_S) > 1e-9:
        raise refuse("model_params.step_time", f"{step}: lyftprep takes every frame ({FRAME_TIME_S} s at 10 Hz)")
    threshold = float(_get(doc, "raster_params.filter_agents_threshold", where))
    out = {
        "raster_size_px": [w, h],
        "pixel_size_m": px,
        "ego_center": list(ego),
        "history_steps": history + 1,  # l5kit counts past frames; lyftprep counts the present one too
        "future_steps": future,
        "output_grid": w // CELL_PX,
        "filter_threshold": threshold,
        "step_time_s": step,
    }
    if "render_ego_history" in doc["model_params"]:
        out["render_ego_history"] = bool(doc["model_params"]["render_ego_history"])
    try:
        FeatureParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in out.items()})
    except ValueError as exc:
        raise CatalogError(f"l5kit config '{where}'", str(exc)) from None
    return out


def read_l5kit_config(path: str) -> dict:
    """The ``features:`` of the l5kit config file ``path``."""
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise CatalogError(f"--l5kit-config '{path}'", f"cannot read it: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise CatalogError(f"--l5kit-config '{path}'", f"not valid YAML: {exc}") from None
    return features_from_l5kit(doc, path)
