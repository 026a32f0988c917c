"""Tracker presets: the published StanfordIPRL-TRI parameters and their 10 Hz re-estimate for Lyft.

Published values (TRACKING.md §1, from ``covariance.py`` of eddyhkchiu/mahalanobis_3d_multi_object_tracking, at
nuScenes' 2 Hz keyframes) are kept in their 3-D layout, ``[x y z yaw l w h vx vy vz yaw_rate]`` for P0 and Q and
``[x y z yaw l w h]`` for R; the bird's-eye-view matrices take the rows and columns of ``[x y yaw l w h vx vy
yaw_rate]`` (measurement ``[x y yaw l w h]``), which is exact because every matrix is diagonal and Lyft boxes have
no z (TRACKING.md §2). Whether the height residual enters the association distance is a preset field
(``height_in_distance``): the published distance is 7-D and does use it.

Presets:
- ``nuscenes-verbatim`` (the default): everything as published and counted in frames (max_age 2, min_hits 3, gate 11,
  the height residual in the distance), with the published quirk that a class's tracker only advances in frames holding
  a detection of that class. At 10 Hz a track then dies after 0.2 s without a match and is confirmed after 0.3 s.
  Default because it is what the study ran ("the same parameters as suggested in their work") and because it tracks the
  real sample better than ``lyft-10hz`` (IDSW 44 vs 124, MOTA 0.900 vs 0.746, IDF1 0.79 vs 0.59 against the dataset
  identities; see ``benchmarks/bench_tracker.py``). On the real scene its tracks, confirmed rows and filtered states
  equal the published code's run on the same boxes (``tests/tracking/test_published.py``). Until issue 26 it left h out
  of the distance (5-D), which paired 12 % of the real scene's detection rows differently (307 tracks against the
  published 326); the fix changed its output and its fingerprint, so its caches rebuild.
- ``lyft-10hz``: Q re-estimated from Lyft ground truth at 10 Hz (``estimate_q.py``), R and P0 as published
  (they describe detector error, not the frame rate), max_age and min_hits scaled to the same seconds as
  published (1.0 s → 10 frames, 1.5 s → 15 frames), and every class's tracker advances every frame, so a track
  ages whether or not its class has a detection in that frame (the quirk only made sense for sparse 2 Hz
  keyframes; at 10 Hz it would keep a lone cyclist's track alive for as long as no other cyclist shows up).
  Measured on the real sample, its 1 s coasting is what costs it: a coasting track's covariance grows with the
  per-frame Q (which the published recipe also uses for the velocities) until its Mahalanobis distance to
  another object's detection beats that object's own track, and 1.5 s to confirm leaves short tracks
  unconfirmed (misses). **No h in its distance** (``height_in_distance=False``), decided by measurement on the
  real scene: with h it scores worse against the dataset identities (IDSW 128 vs 124, IDF1 0.570 vs 0.590, MOTA
  0.7454 vs 0.7458, 190 vs 182 tracks), and without it the preset keeps its output and fingerprint bit for bit.
  (Its h is still filtered; h is uncoupled from every other state, so that changes nothing else.)
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from lyftprep.tracking.classes import TRACKER_CLASSES

STATE_DIM = 9  # [x, y, yaw, l, w, h, vx, vy, yaw_rate]
MEAS_DIM = 6  # [x, y, yaw, l, w, h]
HEIGHT = 5  # the index of h in both
_BEV_STATE = [0, 1, 3, 4, 5, 6, 7, 8, 10]  # from [x y z yaw l w h vx vy vz yaw_rate]
_BEV_MEAS = [0, 1, 3, 4, 5, 6]  # from [x y z yaw l w h]

# Published P0 (its first 7 entries are R) and Q, full precision, per class (trailer unused: no Lyft label).
PUBLISHED_P0: dict[str, tuple[float, ...]] = {
    "bicycle": (0.05390982, 0.05039431, 0.01863044, 1.29464435, 0.02713823, 0.01169572, 0.01295084,
                0.04560422, 0.04097244, 0.01725477, 1.21635902),
    "bus": (0.17546469, 0.13818929, 0.05947248, 0.1979503, 0.78867322, 0.05507407, 0.06684149,
            0.13263319, 0.11508148, 0.05033665, 0.22529652),
    "car": (0.08900372, 0.09412005, 0.03265469, 1.00535696, 0.10912802, 0.02359175, 0.02455134,
            0.08120681, 0.08224643, 0.02266425, 0.99492726),
    "motorcycle": (0.04052819, 0.0398904, 0.01511711, 1.06442726, 0.03291016, 0.00957574, 0.0111605,
                   0.0437039, 0.04327734, 0.01465631, 1.30414345),
    "pedestrian": (0.03855275, 0.0377111, 0.02482115, 2.0751833, 0.02286483, 0.0136347, 0.0203149,
                   0.04237008, 0.04092393, 0.01482923, 2.0059979),
    "truck": (0.14862173, 0.1444596, 0.05417157, 0.73122169, 0.69387238, 0.05484365, 0.07748085,
              0.10683797, 0.10248689, 0.0378078, 0.76188901),
}  # fmt: skip
# Published Q for (x, y, z, yaw); l, w, h get 0 and the velocities reuse the same four values.
PUBLISHED_Q_POS: dict[str, tuple[float, float, float, float]] = {
    "bicycle": (1.98881347e-02, 1.36552276e-02, 5.10175742e-03, 1.33430252e-01),
    "bus": (1.17729925e-01, 8.84659079e-02, 1.17616440e-02, 2.09050032e-01),
    "car": (1.58918523e-01, 1.24935318e-01, 5.35573165e-03, 9.22800791e-02),
    "motorcycle": (3.23647590e-02, 3.86650974e-02, 5.47421635e-03, 2.34967407e-01),
    "pedestrian": (3.34814566e-02, 2.47354921e-02, 5.94592529e-03, 4.24962535e-01),
    "truck": (9.45275998e-02, 9.45620374e-02, 8.38061721e-03, 1.41680460e-01),
}

# Lyft 10 Hz second-difference variances (x m², y m², yaw rad², per frame), from the real sample scene
# (../shared/data/lyft-sample/single_scene.zarr, scene 0) by ``estimate_q.estimate_q``; tests re-derive them.
LYFT_10HZ_Q_MEASURED: dict[str, tuple[float, float, float, int]] = {
    "bicycle": (0.02154106574783916, 0.016823219389083332, 0.10582309919929815, 49),
    "car": (0.09756145141959571, 0.08579132208865996, 0.0047720234627364015, 5083),
    "pedestrian": (0.0018862183916471724, 0.0040266011986671915, 0.36729966729583224, 253),
}
# Classes the sample holds no (or too few) triples of borrow the Lyft/published ratio of a similar class.
LYFT_Q_PROXY: dict[str, str] = {"bus": "car", "truck": "car", "motorcycle": "bicycle"}


def _lyft_q_xy_yaw(name: str) -> tuple[float, float, float]:
    if name in LYFT_10HZ_Q_MEASURED:
        return LYFT_10HZ_Q_MEASURED[name][:3]
    proxy = LYFT_Q_PROXY[name]
    measured = LYFT_10HZ_Q_MEASURED[proxy][:3]
    pub_proxy, pub = PUBLISHED_Q_POS[proxy], PUBLISHED_Q_POS[name]
    return tuple(m * pub[i] / pub_proxy[i] for m, i in zip(measured, (0, 1, 3)))  # type: ignore[return-value]


LYFT_10HZ_Q: dict[str, tuple[float, float, float]] = {name: _lyft_q_xy_yaw(name) for name in TRACKER_CLASSES}


@dataclass(frozen=True)
class ClassModel:
    """One class's diagonal covariances in the BEV layout (per-frame units)."""

    p0: np.ndarray  # (9,) initial state variances
    q: np.ndarray  # (9,) process noise
    r: np.ndarray  # (6,) measurement noise


@dataclass(frozen=True)
class TrackerPreset:
    """Everything that decides the tracker's output besides the scene."""

    name: str
    max_age_frames: int  # a track dies after this many frames in a row without a match
    min_hits_frames: int  # a track is confirmed from this many matches on (and in its class's first frames)
    gate: float  # Mahalanobis gate on sqrt(d^T S^-1 d)
    advance_all_classes: bool  # False: the published quirk (a class advances only in frames with its detections)
    classes: dict[str, ClassModel]
    height_in_distance: bool = True  # the h residual enters the Mahalanobis distance (published: yes)

    @property
    def distance_dim(self) -> int:
        """How many leading measurement components the association distance uses (h is the last one)."""
        return MEAS_DIM if self.height_in_distance else HEIGHT

    def fingerprint(self) -> str:
        """Stable digest of every number that can reach the output (changes when any such constant does).

        The h entries (P0, Q and R of the height) only reach a row's ID and confirmed flag through the distance,
        so a preset without h in the distance digests exactly what it did before h was tracked (``lyft-10hz``
        keeps its fingerprint and its bytes); one with h adds them (``nuscenes-verbatim`` changed with that).
        """
        h = hashlib.sha256()
        h.update(
            f"{self.name}|{self.max_age_frames}|{self.min_hits_frames}|{self.gate!r}|"
            f"{self.advance_all_classes}".encode()
        )
        state_wo_h = [i for i in range(STATE_DIM) if i != HEIGHT]
        for name in TRACKER_CLASSES:
            m = self.classes[name]
            h.update(name.encode())
            for a in (m.p0[state_wo_h], m.q[state_wo_h], m.r[:HEIGHT]):
                h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
        if self.height_in_distance:
            h.update(b"|height_in_distance")
            for name in TRACKER_CLASSES:
                m = self.classes[name]
                h.update(np.array([m.p0[HEIGHT], m.q[HEIGHT], m.r[HEIGHT]], dtype="<f8").tobytes())
        return h.hexdigest()[:16]


def _published_model(name: str) -> ClassModel:
    p0 = np.asarray(PUBLISHED_P0[name], dtype=np.float64)
    q4 = PUBLISHED_Q_POS[name]
    q = np.array([*q4, 0.0, 0.0, 0.0, *q4], dtype=np.float64)
    return ClassModel(p0=p0[_BEV_STATE].copy(), q=q[_BEV_STATE].copy(), r=p0[:7][_BEV_MEAS].copy())


def _lyft_model(name: str) -> ClassModel:
    base = _published_model(name)
    qx, qy, qyaw = LYFT_10HZ_Q[name]
    q = np.array([qx, qy, qyaw, 0.0, 0.0, 0.0, qx, qy, qyaw], dtype=np.float64)
    return ClassModel(p0=base.p0, q=q, r=base.r)


NUSCENES_HZ = 2.0
LYFT_HZ = 10.0
PUBLISHED_MAX_AGE = 2
PUBLISHED_MIN_HITS = 3
PUBLISHED_GATE = 11.0

PRESETS: dict[str, TrackerPreset] = {
    "nuscenes-verbatim": TrackerPreset(
        name="nuscenes-verbatim",
        max_age_frames=PUBLISHED_MAX_AGE,
        min_hits_frames=PUBLISHED_MIN_HITS,
        gate=PUBLISHED_GATE,
        advance_all_classes=False,
        classes={name: _published_model(name) for name in TRACKER_CLASSES},
    ),
    "lyft-10hz": TrackerPreset(
        name="lyft-10hz",
        max_age_frames=round(PUBLISHED_MAX_AGE * LYFT_HZ / NUSCENES_HZ),  # 1.0 s
        min_hits_frames=round(PUBLISHED_MIN_HITS * LYFT_HZ / NUSCENES_HZ),  # 1.5 s
        gate=PUBLISHED_GATE,
        advance_all_classes=True,
        classes={name: _lyft_model(name) for name in TRACKER_CLASSES},
        height_in_distance=False,  # measured: see the module docstring
    ),
}
DEFAULT_PRESET = "nuscenes-verbatim"
