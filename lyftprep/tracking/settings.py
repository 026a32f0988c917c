"""Noise settings: the names the catalog declares, parsed into typed settings, and the one stage function.

Names (CONTRACT.md): ``none`` (the dataset's identities), ``idswitch-p<P>-<MODE>`` (synthetic switches, e.g.
``idswitch-p0.02-N``; MODE in 1, 2, N; P a decimal probability per track), ``tracker-<PRESET>`` (the real
tracker, ``tracker-lyft-10hz`` or ``tracker-nuscenes-verbatim``). A setting also carries the catalog's seed.

``assign_identities(scene, setting)`` is pure: a scene and a setting in, identities per agent row out.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

import numpy as np

from lyftprep.errors import CatalogError
from lyftprep.labels import DEFAULT_FILTER_THRESHOLD
from lyftprep.scene import Scene
from lyftprep.tracking.idswitch import MODES, apply_idswitch
from lyftprep.tracking.kalman import track_scene
from lyftprep.tracking.perception import NoisePart, is_detection_noise, parse_part
from lyftprep.tracking.presets import PRESETS

KINDS = ("none", "idswitch", "tracker", "detection")
# Bump when an algorithm changes its output for the same parameters (part of every fingerprint).
ALGORITHM_VERSION = {"none": 1, "idswitch": 1, "tracker": 1, "detection": 1}

_IDSWITCH = re.compile(r"idswitch-p(?P<p>[0-9]+(?:\.[0-9]+)?)-(?P<mode>[12N])")
_TRACKER = re.compile(r"tracker-(?P<preset>[a-z0-9][a-z0-9-]*)")

# The study's sweep (STUDY.md §3): identity-switch chance per track from 0 to 20 %, in mode 1 (the paper's
# "chance of 1 identity switch per track"; its mode-1 result at 1 % is the same experiment as the sweep's 1 %
# point), densest around the 0.8-2 % region the paper discusses; and the three modes at 1 %.
STUDY_SWEEP_P = (0.0, 0.002, 0.005, 0.008, 0.01, 0.02, 0.05, 0.1, 0.2)
STUDY_SWEEP_MODE = "1"
STUDY_MODES_P = 0.01


def format_p(p: float) -> str:
    """A probability as a setting name writes it: ``0.02``, ``0.2``, ``0`` (positional, shortest round trip)."""
    return np.format_float_positional(float(p), trim="-")


def idswitch_name(p: float, mode: str) -> str:
    return f"idswitch-p{format_p(p)}-{mode}"


@dataclass(frozen=True)
class NoiseSetting:
    """One noise setting. ``p``/``mode``/``radius_m`` matter for ``idswitch``, ``preset`` for ``tracker``."""

    name: str
    kind: str  # "none" | "idswitch" | "tracker"
    p: float = 0.0
    mode: str | None = None  # "1" | "2" | "N"
    preset: str | None = None
    seed: int = 0
    radius_m: float = 5.0
    label_threshold: float = DEFAULT_FILTER_THRESHOLD  # which rows are detections (tracker classes, partners)
    # ``detection``: the noise parts in order and the identity source run on the noisy detections (the name)
    parts: tuple[NoisePart, ...] = ()
    identity: NoiseSetting | None = None

    @classmethod
    def parse(cls, name: str, seed: int = 0, hooks: dict[str, str] | None = None, **overrides) -> NoiseSetting:
        """A setting from its catalog name; ``overrides`` set other fields (e.g. ``radius_m=3.0``); ``hooks``: the
        catalog's ``noise_hooks:`` for a detection-noise composition's ``hook(<name>)`` parts."""
        where = f"noise setting {name!r}"
        if not isinstance(name, str):
            raise CatalogError(where, "a noise setting name must be a string")
        if is_detection_noise(name):
            parts, identity = parse_detection_noise(name, seed, hooks)  # a bad part is named
            if overrides:
                raise CatalogError(where, f"a detection-noise setting takes no fields, got {sorted(overrides)}")
            return cls(name=name, kind="detection", seed=int(seed), parts=tuple(parts), identity=identity)
        if name == "none":
            setting = cls(name=name, kind="none", seed=seed)
        elif m := _IDSWITCH.fullmatch(name):
            p = float(m["p"])
            if not 0.0 <= p <= 1.0:
                raise CatalogError(where, f"probability {m['p']} is not within [0, 1]")
            setting = cls(name=name, kind="idswitch", p=p, mode=m["mode"], seed=seed)
        elif m := _TRACKER.fullmatch(name):
            if m["preset"] not in PRESETS:
                raise CatalogError(where, f"unknown tracker preset {m['preset']!r}; known: {', '.join(PRESETS)}")
            setting = cls(name=name, kind="tracker", preset=m["preset"], seed=seed)
        else:
            raise CatalogError(
                where,
                "unknown noise setting; expected 'none', 'idswitch-p<P>-<MODE>' (e.g. 'idswitch-p0.02-N', "
                f"MODE in {', '.join(MODES)}) or 'tracker-<PRESET>' (PRESET in {', '.join(PRESETS)})",
            )
        if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0:
            raise CatalogError(where, f"seed must be a non-negative integer, got {seed!r}")
        allowed = {"radius_m", "label_threshold"}  # the name decides kind, p, mode and preset
        unknown = set(overrides) - allowed
        if unknown:
            raise CatalogError(where, f"unknown field(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
        setting = replace(setting, seed=int(seed), **overrides)
        setting.validate()
        return setting

    def validate(self) -> None:
        where = f"noise setting {self.name!r}"
        if self.kind not in KINDS:
            raise CatalogError(where, f"kind {self.kind!r} not in {KINDS}")
        if self.kind == "idswitch":
            if self.mode not in MODES:
                raise CatalogError(where, f"mode {self.mode!r} not in {MODES}")
            if not 0.0 <= float(self.p) <= 1.0:
                raise CatalogError(where, f"p={self.p} is not within [0, 1]")
            if not float(self.radius_m) > 0.0:
                raise CatalogError(where, f"radius_m={self.radius_m} must be positive")
        if self.kind == "tracker" and self.preset not in PRESETS:
            raise CatalogError(where, f"unknown tracker preset {self.preset!r}")

    def fingerprint(self) -> str:
        """A stable string of everything that affects this setting's output (not the name itself)."""
        v = ALGORITHM_VERSION[self.kind]
        if self.kind == "detection":
            noise = "+".join(p.fingerprint() for p in self.parts)
            return f"detnoise/v{v}/{noise}/seed={self.seed}/identity={self.identity.fingerprint()}"
        if self.kind == "none":
            return f"none/v{v}"
        if self.kind == "idswitch":
            return (
                f"idswitch/v{v}/p={float(self.p)!r}/mode={self.mode}/seed={self.seed}/"
                f"radius_m={float(self.radius_m)!r}/label_threshold={float(self.label_threshold)!r}"
            )
        preset = PRESETS[self.preset]
        return (
            f"tracker/v{v}/preset={self.preset}:{preset.fingerprint()}/label_threshold={float(self.label_threshold)!r}"
        )


def is_identity_source(text: str) -> bool:
    """Whether ``text`` names an identity source (``none``, a switch setting or a tracker), well-formed or not."""
    return text == "none" or text.startswith(("idswitch-", "tracker-"))


def parse_detection_noise(
    name: str, seed: int = 0, hooks: dict[str, str] | None = None
) -> tuple[list[NoisePart], NoiseSetting]:
    """A composition ``<part>+<part>+...[+<identity source>]`` → its noise parts and its identity source
    (``none`` when it names none). Every part is validated; an identity source anywhere but last, or a second
    one, is an error naming it. ``hooks``: the catalog's ``noise_hooks:`` for ``hook(<name>)`` parts."""
    where = f"noise setting {name!r}"
    texts = name.split("+")
    if any(not t for t in texts):
        raise CatalogError(where, "an empty part (two '+' in a row, or one at an end)")
    identity_text = texts[-1] if is_identity_source(texts[-1]) else "none"
    noise_texts = texts[:-1] if is_identity_source(texts[-1]) else texts
    for t in noise_texts:
        if is_identity_source(t):
            raise CatalogError(where, f"identity source {t!r} must be the last part")
    if not noise_texts:
        raise CatalogError(where, "a composition needs at least one detection-noise part before its identity source")
    parts = [parse_part(t, where, hooks) for t in noise_texts]
    try:
        identity = NoiseSetting.parse(identity_text, seed=seed)
    except CatalogError as exc:
        raise CatalogError(where, f"identity source {identity_text!r}: {exc}") from exc
    return parts, identity


@dataclass(frozen=True)
class Identities:
    """A noise setting's identities for every agent row of one scene."""

    track_id: np.ndarray  # (N,) int64: the identity the history side of the features uses
    confirmed: np.ndarray  # (N,) bool: False for a tracker's unconfirmed or untracked rows
    stats: dict


def assign_identities(scene: Scene, setting: NoiseSetting) -> Identities:
    """The stage function: identities of ``scene``'s agent rows under ``setting`` (pure, no I/O). A
    detection-noise setting's identities belong to its noisy rows, not the scene's: see
    :func:`lyftprep.tracking.composition.run_composition`."""
    if setting.kind == "detection":
        raise CatalogError(
            f"noise setting {setting.name!r}",
            "a detection-noise setting identifies its noisy detections, not the scene's rows: use "
            "lyftprep.tracking.composition.run_composition",
        )
    if setting.kind == "none":
        return Identities(
            track_id=np.asarray(scene.track_id, dtype=np.int64).copy(),
            confirmed=np.ones(scene.n_agents, dtype=bool),
            stats={},
        )
    if setting.kind == "idswitch":
        ids, stats = apply_idswitch(
            scene,
            p=setting.p,
            mode=setting.mode,
            seed=setting.seed,
            radius_m=setting.radius_m,
            label_threshold=setting.label_threshold,
        )
        return Identities(track_id=ids, confirmed=np.ones(scene.n_agents, dtype=bool), stats=stats)
    if setting.kind == "tracker":
        res = track_scene(scene, PRESETS[setting.preset], label_threshold=setting.label_threshold)
        return Identities(track_id=res.track_id, confirmed=res.confirmed, stats=res.stats)
    raise CatalogError(f"noise setting {setting.name!r}", f"unknown kind {setting.kind!r}")


def study_sweep(ps: tuple[float, ...] = STUDY_SWEEP_P, mode: str = STUDY_SWEEP_MODE) -> list[str]:
    """The study's first experiment: identity-switch chance per track from 0 to 20 % (one mode)."""
    return [idswitch_name(p, mode) for p in ps]


def study_modes(p: float = STUDY_MODES_P) -> list[str]:
    """The study's second experiment: the three switch modes at 1 %."""
    return [idswitch_name(p, mode) for mode in MODES]


def study_noise_settings() -> list[str]:
    """Every setting the study needs, without duplicates: ``none``, the tracker presets, the sweep, the modes."""
    names = ["none", *(f"tracker-{p}" for p in PRESETS), *study_sweep(), *study_modes()]
    return list(dict.fromkeys(names))
