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


def detection_coverage(scene: Scene, det: Detections, label_threshold: float = DEFAULT_FILTER_THRESHOLD) -> dict:
    """Per ground-truth agent row (clean rows passing the label filter; each a possible present frame): how
    many have no detection of their own in their frame and how many have two or more.

    A row's own detection is a noisy row of the same frame made from it (``source_row``) that passes the label
    filter; a false positive (-1) is no one's, and a stale row shown in a later frame (latency) is not the present
    detection of the row it came from. Pure: counts only; all these agents stay scored (PROTOCOL.md)."""
    gt = np.flatnonzero(scene.label_pass(label_threshold))
    own = det.source_row >= 0
    shown = det.scene.label_pass(label_threshold) & own
    src = det.source_row[shown]
    same_frame = det.scene.agent_frame[shown] == scene.agent_frame[src]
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
    thr = label_threshold
    gt = scene.label_pass(thr)
    hyp = det.scene.label_pass(thr) & np.asarray(ident.confirmed, dtype=bool)
    scores = score_tracks(
        scene.n_frames,
        (scene.agent_frame[gt], scene.track_id[gt], scene.centroid_m[gt]),
        (det.scene.agent_frame[hyp], ident.track_id[hyp], det.scene.centroid_m[hyp]),
    )
    return {**scores, **detection_coverage(scene, det, thr)}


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
