"""Detection noise, then identities, then the tracker's errors: one composition run directly on a scene.

``drop-p0.1+jitter-0.3m+tracker-lyft-10hz`` perturbs the scene's boxes (``perception``), gives the noisy boxes
identities with the last part (the dataset's ids where the name has none, a switch setting, or a tracker run on
the noisy boxes), and scores those identities against the clean scene's (``scoring.score_tracks``): ground truth
are the clean rows that pass the label filter, at their true positions; hypotheses are the noisy rows that pass
the filter (with their possibly confused labels) and are confirmed, at their noisy positions. No cache is
involved here; the cache builds them as noise settings of kind ``detection`` (``NoiseSetting.parse`` of such a
name, :func:`run_setting`; lyftprep.shards.detections).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lyftprep.labels import DEFAULT_FILTER_THRESHOLD
from lyftprep.scene import Scene
from lyftprep.tracking.perception import Detections, NoisePart, apply_parts
from lyftprep.tracking.scoring import combine, score_tracks
from lyftprep.tracking.settings import Identities, NoiseSetting, assign_identities, parse_detection_noise


@dataclass(frozen=True)
class Composition:
    """A parsed detection-noise setting: its noise parts in order and its identity source."""

    name: str
    parts: list[NoisePart]
    identity: NoiseSetting
    seed: int = 0

    @classmethod
    def parse(cls, name: str, seed: int = 0, hooks: dict[str, str] | None = None) -> Composition:
        """``hooks``: the catalog's ``noise_hooks:`` (``CatalogConfig.noise_hooks``) for ``hook(<name>)`` parts."""
        parts, identity = parse_detection_noise(name, seed, hooks)
        return cls(name=name, parts=parts, identity=identity, seed=int(seed))

    def fingerprint(self) -> str:
        """Everything that decides the output: each part's family, version and parameters, the seed, and the
        identity source's own fingerprint."""
        noise = "+".join(p.fingerprint() for p in self.parts)
        return f"detnoise/v1/{noise}/seed={self.seed}/identity={self.identity.fingerprint()}"


def run_composition(scene: Scene, comp: Composition) -> tuple[Detections, Identities]:
    """The noisy detections of ``scene`` and their identities under ``comp`` (pure, seeded)."""
    det = apply_parts(scene, comp.parts, comp.seed)
    return det, assign_identities(det.scene, comp.identity)


def run_setting(scene: Scene, setting: NoiseSetting) -> tuple[Detections, Identities]:
    """:func:`run_composition` of a catalog setting of kind ``detection`` (its parts, seed and identity source)."""
    if setting.kind != "detection":
        raise ValueError(f"noise setting {setting.name!r} is not a detection-noise setting")
    det = apply_parts(scene, list(setting.parts), setting.seed)
    return det, assign_identities(det.scene, setting.identity)


# The ground-truth agents a detection-noise setting leaves scored without their own present detection
# (pipelines/PROTOCOL.md, "Detection noise: which ground-truth agents are scored").
COVERAGE_KEYS = ("gt_agent_rows", "gt_detection_missing", "gt_detection_duplicated")


@dataclass(frozen=True)
class NoisyRows:
    """The noisy rows a tracking score needs, scene-relative and sorted by frame: from a composition run on the
    scene (:meth:`of`) or from a built setting's stored rows (``DETECTIONS``), so both score alike."""

    frame: np.ndarray  # (N,) frame of each noisy row
    track_id: np.ndarray  # (N,) the setting's identity
    confirmed: np.ndarray  # (N,) bool
    xy: np.ndarray  # (N, 2) float64 world centroid
    label_pass: np.ndarray  # (N,) bool: drawn, scored as a detection
    source_row: np.ndarray  # (N,) the clean scene's row it was made from (-1: a false positive)

    @classmethod
    def of(cls, det: Detections, ident: Identities, label_threshold: float = DEFAULT_FILTER_THRESHOLD) -> NoisyRows:
        s = det.scene
        return cls(
            frame=s.agent_frame,
            track_id=np.asarray(ident.track_id, dtype=np.int64),
            confirmed=np.asarray(ident.confirmed, dtype=bool),
            xy=np.asarray(s.centroid_m, dtype=np.float64),
            label_pass=s.label_pass(label_threshold),
            source_row=np.asarray(det.source_row, dtype=np.int64),
        )


def detection_coverage(scene: Scene, det: Detections, label_threshold: float = DEFAULT_FILTER_THRESHOLD) -> dict:
    """Per ground-truth agent row (clean rows passing the label filter; each a possible present frame): how
    many have no detection of their own in their frame and how many have two or more.

    A row's own detection is a noisy row of the same frame made from it (``source_row``) that passes the label
    filter; a false positive (-1) is no one's, and a stale row shown in a later frame (latency) is not the present
    detection of the row it came from. Pure: counts only; all these agents stay scored (PROTOCOL.md)."""
    s = det.scene
    return _coverage(scene, s.agent_frame, s.label_pass(label_threshold), det.source_row, label_threshold)


def _coverage(scene: Scene, frame: np.ndarray, label_pass: np.ndarray, source_row: np.ndarray,
              label_threshold: float) -> dict:  # fmt: skip
    gt = np.flatnonzero(scene.label_pass(label_threshold))
    shown = label_pass & (source_row >= 0)
    src = source_row[shown]
    same_frame = frame[shown] == scene.agent_frame[src]
    n = np.bincount(src[same_frame], minlength=scene.n_agents)[gt]
    return {
        "gt_agent_rows": int(gt.shape[0]),
        "gt_detection_missing": int(np.count_nonzero(n == 0)),
        "gt_detection_duplicated": int(np.count_nonzero(n > 1)),
    }


def score_composition(
    scene: Scene, det: Detections, ident: Identities, label_threshold: float = DEFAULT_FILTER_THRESHOLD
) -> dict:
    """Tracking metrics of noisy detections with identities against the clean scene's dataset identities, with
    the ground-truth agent rows whose own present detection is missing or duplicated (:func:`detection_coverage`)."""
    return score_noisy_rows(scene, NoisyRows.of(det, ident, label_threshold), label_threshold)


def score_noisy_rows(scene: Scene, rows: NoisyRows, label_threshold: float = DEFAULT_FILTER_THRESHOLD) -> dict:
    """:func:`score_composition` of noisy rows however they were obtained (run here, or read from the cache)."""
    gt = scene.label_pass(label_threshold)
    hyp = rows.label_pass & rows.confirmed
    scores = score_tracks(
        scene.n_frames,
        (scene.agent_frame[gt], scene.track_id[gt], scene.centroid_m[gt]),
        (rows.frame[hyp], rows.track_id[hyp], rows.xy[hyp]),
    )
    return {**scores, **_coverage(scene, rows.frame, rows.label_pass, rows.source_row, label_threshold)}


def score_compositions(
    scenes: Sequence[Scene], names: Sequence[str], seed: int = 0, hooks: dict[str, str] | None = None
) -> list[dict]:
    """One overall row per name over ``scenes`` (counts summed, as ``scoring.combine``), with the ground-truth
    agent rows whose present detection is missing or duplicated and the noise stats."""
    rows = []
    for name in names:
        comp = Composition.parse(name, seed, hooks)
        per_scene, stats = [], {}
        for scene in scenes:
            det, ident = run_composition(scene, comp)
            per_scene.append(score_composition(scene, det, ident))
            for k, v in det.stats.items():
                stats[k] = stats.get(k, 0) + v
        coverage = {k: sum(r[k] for r in per_scene) for k in COVERAGE_KEYS}
        scores = combine(per_scene)
        rows.append({"noise": name, **scores, **coverage, **{f"stat_{k}": v for k, v in stats.items()}})
    return rows
