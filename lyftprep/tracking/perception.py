"""Detection noise: what an imperfect perception stack would have reported instead of the dataset's boxes.

The dataset's boxes are near-perfect detections. Each family here perturbs them the way real perception errs —
missed detections, false positives, localisation noise, class confusion, latency — as a pure, seeded function of
one scene's detections: ``Detections`` in, ``Detections`` out, a ``numpy.random.Generator`` given. They compose
with ``+`` in a name (``drop-p0.1+jitter-0.3m``) and are applied left to right; an identity source (the dataset's
ids, a synthetic switch setting or a tracker) then runs on the result (``lyftprep.tracking.composition``).

Names (one part each; numbers are plain decimals):

- ``drop-p<P>``: every detection is missed independently with probability P.
- ``droprun-p<P>-<L>f``: at each of a track's rows a miss run starts with probability P; it hides that row and the
  track's next L-1 rows (in frame order).
- ``droprange-<NEAR>m-<FAR>m``: missed with a probability rising linearly from 0 at NEAR to 1 at FAR metres from
  the AV.
- ``fp-r<RATE>``: Poisson(RATE) false positives per frame, each with a fresh identity: the extent and label
  probabilities of a random real row of the scene, placed uniformly in the frame's detection area (the bounding
  rectangle of its boxes, 5 m wider each way; ±50 m around the AV in an empty frame), uniform heading, no velocity.
- ``jitter-<S>m``: centroids move by N(0, S²) per axis.
- ``yawjitter-<S>deg``: headings move by N(0, S²) degrees (wrapped into [-π, π)).
- ``sizejitter-<S>m``: length, width and height move by N(0, S²) each, kept at least 0.05 m.
- ``confuse``: each row's label is drawn from its own label probabilities and reported one-hot; the usual label
  filter and tracker classes then see the drawn label (a drawn UNKNOWN fails the filter, an uncertain row may pass).
- ``latency-<K>f``: frame f shows the detections of frame f-K (stale positions); the first K frames show none.
- ``hook(<module>:<function>[,name=value...])`` or ``hook(<name>[,...])``: a user-defined family (see below);
  ``<name>`` is registered in the catalog's ``noise_hooks:`` (name: module:function) or by an installed package in
  the entry point group ``lyftprep.noise`` (the catalog wins for a name both declare).

Every level-0 part (``drop-p0``, ``jitter-0m``, ``fp-r0``, ``latency-0f`` ...) returns its input bit for bit. The
random draws of a part do not depend on its level (common random numbers: ``drop-p0.2`` misses a superset of
``drop-p0.1``'s rows), and each part draws from its own stream ``SeedSequence(seed, spawn_key=(scene, position))``,
so a scene's noise does not depend on which other scenes are processed or in what order.

A user-defined family is a function ``fn(detections: Detections, rng: numpy.random.Generator, **params) ->
Detections`` that keeps ``source_row`` meaningful (-1 for rows it invents) and may set ``scene.track_id`` (the
identities: they are the composition's when it names no identity source; a tracker or switch setting last
replaces them). Declare its version with the ``noise_hook(version=...)`` decorator; the fingerprint holds
``module:function``, the name it was registered under (if any), its parameters and that version, so a changed
hook must bump its version.

Buildable: ``NoiseSetting.parse`` gives such a name a setting of kind ``detection``; the cache stores its noisy
rows once per shard and per sample what they change in the inputs (``lyftprep.shards.detections``).
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lyftprep.errors import CatalogError
from lyftprep.labels import N_LABELS
from lyftprep.scene import Scene

ROW_FIELDS = ("centroid_m", "extent_m", "yaw_rad", "velocity_mps", "track_id", "label_probabilities")
MIN_EXTENT_M = 0.05
FP_MARGIN_M = 5.0
_NUM = r"[0-9]+(?:\.[0-9]+)?"


@dataclass(frozen=True)
class Detections:
    """One scene's detections: ``scene`` holds their rows (positions, extents, headings, labels, ``track_id`` =
    their identities so far), ``source_row`` the clean scene's row each comes from (-1: a false positive)."""

    scene: Scene
    source_row: np.ndarray  # (N,) int64
    stats: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def of(cls, scene: Scene) -> Detections:
        """The scene's own boxes, unperturbed, identified by the dataset's ``track_id``."""
        return cls(scene=scene, source_row=np.arange(scene.n_agents, dtype=np.int64), stats={})

    def take(self, rows: np.ndarray) -> Detections:
        """The detections at ``rows`` (sorted scene-relative rows), with the frame offsets recounted."""
        rows = np.asarray(rows, dtype=np.int64)
        s = self.scene
        offsets = np.searchsorted(rows, s.agent_offsets).astype(np.int64)
        fields = {name: getattr(s, name)[rows] for name in ROW_FIELDS}
        return dataclasses.replace(
            self,
            scene=dataclasses.replace(s, agent_offsets=offsets, _cache={}, **fields),
            source_row=self.source_row[rows],
        )

    def with_rows(self, **fields: np.ndarray) -> Detections:
        """The same rows with some per-row fields replaced."""
        return dataclasses.replace(self, scene=dataclasses.replace(self.scene, _cache={}, **fields))


# --- the families: pure functions of (detections, rng, level) ---------------------------------------------------


def drop_independent(det: Detections, rng: np.random.Generator, p: float) -> Detections:
    """Each detection missed with probability ``p``."""
    u = rng.random(det.scene.n_agents)
    if p == 0.0:
        return det
    return _drop(det, u < p, "missed")


def drop_runs(det: Detections, rng: np.random.Generator, p: float, length: int) -> Detections:
    """Miss runs: a run starts at a track's row with probability ``p`` and hides ``length`` of its rows from there
    (its next rows in frame order, wherever they are)."""
    s = det.scene
    u = rng.random(s.n_agents)
    if p == 0.0 or length == 0:
        return det
    order = np.lexsort((s.agent_frame, s.track_id))
    tid = s.track_id[order]
    first = np.r_[True, tid[1:] != tid[:-1]]
    track_start = np.maximum.accumulate(np.where(first, np.arange(tid.shape[0]), 0))
    starts = np.r_[0, np.cumsum(u[order] < p)]
    i = np.arange(tid.shape[0])
    lo = np.maximum(i + 1 - length, track_start)
    hidden = np.zeros(s.n_agents, dtype=bool)
    hidden[order] = starts[i + 1] - starts[lo] > 0
    return _drop(det, hidden, "missed_in_runs")


def drop_by_range(det: Detections, rng: np.random.Generator, near_m: float, far_m: float) -> Detections:
    """Missed with probability 0 up to ``near_m`` from the AV, rising linearly to 1 at ``far_m``."""
    s = det.scene
    u = rng.random(s.n_agents)
    ego = s.ego_translation_m[s.agent_frame, :2]
    d = np.hypot(*(s.centroid_m - ego).T) if s.n_agents else np.zeros(0)
    p = np.clip((d - near_m) / (far_m - near_m), 0.0, 1.0) if far_m > near_m else (d > near_m).astype(float)
    return _drop(det, u < p, "missed_by_range")


def false_positives(det: Detections, rng: np.random.Generator, rate: float) -> Detections:
    """Poisson(``rate``) false boxes per frame (see the module docstring); each gets a fresh identity."""
    s = det.scene
    n_frames = s.n_frames
    counts = rng.poisson(rate, size=n_frames) if rate > 0 else np.zeros(n_frames, dtype=np.int64)
    n_fp = int(counts.sum())
    if n_fp == 0 or s.n_agents == 0:
        return det
    frame = np.repeat(np.arange(n_frames), counts)
    template = rng.integers(0, s.n_agents, size=n_fp)
    lo_xy, hi_xy = _frame_boxes_extent(s)
    pos = lo_xy[frame] + rng.random((n_fp, 2)) * (hi_xy[frame] - lo_xy[frame])
    yaw = rng.uniform(-np.pi, np.pi, size=n_fp).astype(np.float32)
    fresh = int(s.track_id.max(initial=0)) + 1 + np.arange(n_fp, dtype=np.int64)
    new = {
        "centroid_m": pos,
        "extent_m": s.extent_m[template],
        "yaw_rad": yaw,
        "velocity_mps": np.zeros((n_fp, 2), dtype=s.velocity_mps.dtype),
        "track_id": fresh,
        "label_probabilities": s.label_probabilities[template],
    }
    # New rows go after the real rows of their frame (a stable merge by frame).
    old_frame = s.agent_frame
    all_frame = np.concatenate([old_frame, frame])
    order = np.argsort(all_frame, kind="stable")
    fields = {k: np.concatenate([getattr(s, k), v.astype(getattr(s, k).dtype)])[order] for k, v in new.items()}
    offsets = np.searchsorted(all_frame[order], np.arange(n_frames + 1)).astype(np.int64)
    source = np.concatenate([det.source_row, np.full(n_fp, -1, dtype=np.int64)])[order]
    stats = {**det.stats, "false_positives": det.stats.get("false_positives", 0) + n_fp}
    return Detections(dataclasses.replace(s, agent_offsets=offsets, _cache={}, **fields), source, stats)


def jitter_position(det: Detections, rng: np.random.Generator, sigma_m: float) -> Detections:
    z = rng.standard_normal((det.scene.n_agents, 2))
    if sigma_m == 0.0:
        return det
    return det.with_rows(centroid_m=det.scene.centroid_m + sigma_m * z)


def jitter_yaw(det: Detections, rng: np.random.Generator, sigma_deg: float) -> Detections:
    z = rng.standard_normal(det.scene.n_agents)
    if sigma_deg == 0.0:
        return det
    yaw = det.scene.yaw_rad.astype(np.float64) + np.radians(sigma_deg) * z
    return det.with_rows(yaw_rad=((yaw + np.pi) % (2 * np.pi) - np.pi).astype(det.scene.yaw_rad.dtype))


def jitter_size(det: Detections, rng: np.random.Generator, sigma_m: float) -> Detections:
    z = rng.standard_normal((det.scene.n_agents, 3))
    if sigma_m == 0.0:
        return det
    ext = np.maximum(det.scene.extent_m.astype(np.float64) + sigma_m * z, MIN_EXTENT_M)
    return det.with_rows(extent_m=ext.astype(det.scene.extent_m.dtype))


def confuse_classes(det: Detections, rng: np.random.Generator) -> Detections:
    """Each row reports one label drawn from its own probabilities, one-hot (rows without any keep theirs)."""
    probs = np.asarray(det.scene.label_probabilities, dtype=np.float64)
    u = rng.random(probs.shape[0])
    total = probs.sum(axis=1)
    cdf = np.cumsum(probs, axis=1) / np.where(total > 0, total, 1.0)[:, None]
    drawn = np.minimum((cdf < u[:, None]).sum(axis=1), N_LABELS - 1)
    out = np.zeros_like(det.scene.label_probabilities)
    out[np.arange(probs.shape[0]), drawn] = 1.0
    keep = total <= 0
    out[keep] = det.scene.label_probabilities[keep]
    changed = int(np.count_nonzero(drawn != np.argmax(probs, axis=1) if probs.shape[0] else 0))
    stats = {**det.stats, "relabelled": det.stats.get("relabelled", 0) + changed}
    return dataclasses.replace(det.with_rows(label_probabilities=out), stats=stats)


def latency(det: Detections, rng: np.random.Generator, frames: int) -> Detections:
    """Frame f shows frame f - ``frames``'s detections; the first ``frames`` frames show none."""
    s = det.scene
    if frames == 0:
        return det
    k = min(frames, s.n_frames)
    end = int(s.agent_offsets[s.n_frames - k])
    shown = det.take(np.arange(end))
    offsets = np.concatenate([np.zeros(k, dtype=np.int64), s.agent_offsets[: s.n_frames - k + 1]])
    return dataclasses.replace(shown, scene=dataclasses.replace(shown.scene, agent_offsets=offsets, _cache={}))


def _drop(det: Detections, missed: np.ndarray, key: str) -> Detections:
    out = det.take(np.flatnonzero(~missed))
    return dataclasses.replace(out, stats={**det.stats, key: det.stats.get(key, 0) + int(missed.sum())})


def _frame_boxes_extent(s: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the bounding rectangle of its boxes widened by ``FP_MARGIN_M`` (around the AV where empty)."""
    lo = s.ego_translation_m[:, :2] - 50.0
    hi = s.ego_translation_m[:, :2] + 50.0
    counts = np.diff(s.agent_offsets)
    busy = np.flatnonzero(counts > 0)
    if busy.shape[0]:
        starts = s.agent_offsets[busy]
        lo[busy] = np.minimum.reduceat(s.centroid_m, starts, axis=0) - FP_MARGIN_M
        hi[busy] = np.maximum.reduceat(s.centroid_m, starts, axis=0) + FP_MARGIN_M
    return lo, hi


# --- names ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Family:
    name: str
    pattern: re.Pattern
    apply: Callable
    params: Callable[[re.Match], dict]  # the level(s) from the name's match, typed
    version: int = 1  # bump when the family's output changes for the same parameters


def _f(m: re.Match, key: str) -> float:
    return float(m[key])


FAMILIES: tuple[Family, ...] = (
    Family("drop", re.compile(rf"drop-p(?P<p>{_NUM})"), drop_independent, lambda m: {"p": _f(m, "p")}),
    Family(
        "droprun",
        re.compile(rf"droprun-p(?P<p>{_NUM})-(?P<length>[0-9]+)f"),
        drop_runs,
        lambda m: {"p": _f(m, "p"), "length": int(m["length"])},
    ),
    Family(
        "droprange",
        re.compile(rf"droprange-(?P<near>{_NUM})m-(?P<far>{_NUM})m"),
        drop_by_range,
        lambda m: {"near_m": _f(m, "near"), "far_m": _f(m, "far")},
    ),
    Family("fp", re.compile(rf"fp-r(?P<rate>{_NUM})"), false_positives, lambda m: {"rate": _f(m, "rate")}),
    Family("jitter", re.compile(rf"jitter-(?P<s>{_NUM})m"), jitter_position, lambda m: {"sigma_m": _f(m, "s")}),
    Family("yawjitter", re.compile(rf"yawjitter-(?P<s>{_NUM})deg"), jitter_yaw, lambda m: {"sigma_deg": _f(m, "s")}),
    Family("sizejitter", re.compile(rf"sizejitter-(?P<s>{_NUM})m"), jitter_size, lambda m: {"sigma_m": _f(m, "s")}),
    Family("confuse", re.compile(r"confuse"), confuse_classes, lambda m: {}),
    Family("latency", re.compile(r"latency-(?P<k>[0-9]+)f"), latency, lambda m: {"frames": int(m["k"])}),
)
_HOOK = re.compile(r"hook\((?P<target>[A-Za-z_][\w.]*(?::[A-Za-z_]\w*)?)(?P<params>(?:,[A-Za-z_]\w*=[^,()+]+)*)\)")
ENTRY_POINT_GROUP = "lyftprep.noise"  # installed packages register hooks here: name = "module:function"
FAMILY_PREFIXES = (
    *("drop", "droprun", "droprange", "fp", "jitter", "yawjitter", "sizejitter", "confuse", "latency", "hook"),
)


@dataclass(frozen=True)
class NoisePart:
    """One parsed part of a detection-noise name."""

    text: str
    family: str
    params: dict
    version: str
    registered: str = ""  # the name a hook was registered under (catalog ``noise_hooks:`` or an entry point)

    def fingerprint(self) -> str:
        items = ",".join(f"{k}={v!r}" for k, v in sorted(self.params.items()))
        name = f"/name={self.registered}" if self.registered else ""
        return f"{self.family}{name}/v{self.version}/{items}"


def noise_hook(version: str | int) -> Callable:
    """Declare a function a user-defined detection-noise family of the given version (part of its fingerprint)."""

    def mark(fn: Callable) -> Callable:
        fn.noise_version = str(version)
        return fn

    return mark


def load_hook(target: str, where: str) -> Callable:
    """The function ``module:function``, which must carry a declared version (``noise_hook``)."""
    module, _, name = target.partition(":")
    try:
        fn = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise CatalogError(where, f"cannot load the noise hook {target!r}: {exc}") from exc
    if not callable(fn) or not isinstance(getattr(fn, "noise_version", None), str):
        raise CatalogError(where, f"{target!r} is not a noise hook: decorate it with @noise_hook(version=...)")
    return fn


def registered_hooks(catalog_hooks: dict[str, str] | None = None) -> dict[str, str]:
    """Hook name → ``module:function``: the entry points of group ``lyftprep.noise`` (installed packages), then
    the catalog's ``noise_hooks:`` mapping, which wins for a name both declare (the catalog is the user's)."""
    from importlib import metadata

    found = {ep.name: ep.value for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    return {**found, **(catalog_hooks or {})}


def _resolve_hook(target: str, hooks: dict[str, str] | None, where: str) -> tuple[str, str]:
    """(``module:function``, registered name or "") of a hook part's target."""
    if ":" in target:
        return target, ""
    known = registered_hooks(hooks)
    if target not in known:
        names = ", ".join(sorted(known)) or "none"
        raise CatalogError(
            where,
            f"no noise hook is registered as {target!r} (registered: {names}); name it module:function, declare it "
            f"in the catalog's noise_hooks: or register it in the entry point group {ENTRY_POINT_GROUP!r}",
        )
    return known[target], target


def _hook_value(text: str) -> float | int | str:
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_part(text: str, where: str, hooks: dict[str, str] | None = None) -> NoisePart:
    """One detection-noise part, validated; a ``CatalogError`` naming the part otherwise. ``hooks``: the
    catalog's ``noise_hooks:`` (name → ``module:function``) for ``hook(<name>)`` parts."""
    for fam in FAMILIES:
        if m := fam.pattern.fullmatch(text):
            params = fam.params(m)
            _validate(fam.name, params, f"{where}, part {text!r}")
            return NoisePart(text=text, family=fam.name, params=params, version=str(fam.version))
    if m := _HOOK.fullmatch(text):
        target, registered = _resolve_hook(m["target"], hooks, f"{where}, part {text!r}")
        fn = load_hook(target, f"{where}, part {text!r}")
        params = dict(kv.split("=", 1) for kv in m["params"].split(",") if kv)
        params = {k: _hook_value(v) for k, v in params.items()}
        return NoisePart(text, f"hook:{target}", params, fn.noise_version, registered)
    raise CatalogError(
        where,
        f"part {text!r} is not a detection-noise family; expected one of drop-p<P>, droprun-p<P>-<L>f, "
        "droprange-<NEAR>m-<FAR>m, fp-r<RATE>, jitter-<S>m, yawjitter-<S>deg, sizejitter-<S>m, confuse, "
        "latency-<K>f, hook(<module>:<function>|<registered name>[,name=value...])",
    )


def _validate(family: str, params: dict, where: str) -> None:
    if "p" in params and not 0.0 <= params["p"] <= 1.0:
        raise CatalogError(where, f"probability {params['p']} is not within [0, 1]")
    if family == "droprange" and params["far_m"] < params["near_m"]:
        raise CatalogError(where, f"FAR {params['far_m']} m is nearer than NEAR {params['near_m']} m")
    if family == "droprun" and params["length"] < 1:
        raise CatalogError(where, "a miss run lasts at least 1 frame")


def is_detection_noise(name: str) -> bool:
    """Whether a setting name is (or tries to be) a detection-noise composition."""
    if not isinstance(name, str):
        return False
    first = name.split("+", 1)[0]
    return "+" in name or any(first == p or first.startswith(p + "-") or first.startswith(p + "(") for p in
                              FAMILY_PREFIXES)  # fmt: skip


def apply_parts(scene: Scene, parts: list[NoisePart], seed: int = 0) -> Detections:
    """The scene's detections after each part in turn (pure; each part its own seeded stream)."""
    det = Detections.of(scene)
    for position, part in enumerate(parts):
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(scene.scene_index,
                                                                                          position))))  # fmt: skip
        if part.family.startswith("hook:"):
            fn = load_hook(part.family[len("hook:") :], f"noise part {part.text!r}")
            out = fn(det, rng, **part.params)
            if not isinstance(out, Detections):
                raise TypeError(f"noise hook {part.family[5:]!r} returned {type(out).__name__}, not Detections")
            _check_rows(out, part.text)
            det = out
        else:
            fam = next(f for f in FAMILIES if f.name == part.family)
            det = fam.apply(det, rng, **part.params)
    return det


def _check_rows(det: Detections, part: str) -> None:
    s = det.scene
    n = s.n_agents
    if s.agent_offsets.shape[0] != s.n_frames + 1 or int(s.agent_offsets[-1]) != n or det.source_row.shape != (n,):
        raise ValueError(f"noise part {part!r}: the detections' offsets / source_row do not match their rows")
    for name in ROW_FIELDS:
        if getattr(s, name).shape[0] != n:
            raise ValueError(f"noise part {part!r}: {name} has {getattr(s, name).shape[0]} rows, not {n}")
