"""Synthetic identity-switch noise (TRACKING.md §4): the study's noise settings ``idswitch-p<P>-<MODE>``.

A switch relabels ``track_id`` only. Each dataset track is hit independently with probability ``p``; its switch
frame t* is uniform over the track's frames except its first; its partner is the nearest other agent of the
same tracker class at t* within ``radius_m``; the two identities are exchanged in the affected frames
(mode ``1``: {t*}; ``2``: {t*, t*+1}, both agents present in both; ``N``: t* to the scene's end). Without a
partner the track gets a fresh unused ID in those frames instead (counted). Tracks are processed in sorted ID
order and every (identity, frame) a switch touches is locked, so switches never overlap and IDs stay unique in
every frame.

Randomness: one generator per (seed, scene), ``PCG64(SeedSequence(seed, spawn_key=(scene_index,)))``, so a
scene's noise never depends on which other scenes are built or in what order. The draws do *not* depend on
``p`` or the mode (deliberately: common random numbers). Every track gets two uniforms, in sorted ID order:
``u_hit`` (hit iff ``u_hit < p``) and ``u_frame`` (which frame is t*). So the tracks hit at p = 0.01 are a
subset of those hit at p = 0.02, and modes 1, 2 and N at the same p hit the same tracks at the same t*: the
sweep's points differ only by the variable the study changes.
"""

from __future__ import annotations

import numpy as np

from lyftprep.scene import Scene
from lyftprep.tracking.classes import tracker_class

MODES = ("1", "2", "N")


def noise_generator(seed: int, scene_index: int) -> np.random.Generator:
    """The generator for one scene: depends on (seed, scene index) only."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed), spawn_key=(int(scene_index),))))


class _Locks:
    """Per identity (dataset track index), the inclusive frame intervals some switch already touched."""

    def __init__(self) -> None:
        self._spans: dict[int, list[tuple[int, int]]] = {}

    def free(self, track: int, first: int, last: int) -> bool:
        return all(last < a or first > b for a, b in self._spans.get(track, ()))

    def lock(self, track: int, first: int, last: int) -> None:
        self._spans.setdefault(track, []).append((first, last))


def apply_idswitch(
    scene: Scene,
    p: float,
    mode: str,
    seed: int = 0,
    radius_m: float = 5.0,
    label_threshold: float = 0.5,
) -> tuple[np.ndarray, dict]:
    """Noisy identities for every agent row of ``scene`` → ((N,) int64 track ids, stats).

    Stats count the tracks hit, swapped with a partner, given a fresh ID (no partner), and skipped (a
    single-frame track has no frame after its first; a track whose affected frames an earlier switch locked).
    """
    if mode not in MODES:
        raise ValueError(f"mode {mode!r} not in {MODES}")
    tid = np.asarray(scene.track_id, dtype=np.int64)
    n_rows = tid.shape[0]
    out = tid.copy()
    stats = {"tracks": 0, "hit": 0, "swapped": 0, "fresh": 0, "skipped_single_frame": 0, "skipped_locked": 0}
    if n_rows == 0:
        stats["rows_changed"] = 0
        return out, stats

    frame = scene.agent_frame
    n_frames = scene.n_frames
    cls = tracker_class(scene.label_probabilities, label_threshold)
    xy = np.asarray(scene.centroid_m, dtype=np.float64)
    uniq, track_of_row = np.unique(tid, return_inverse=True)
    n_tracks = uniq.shape[0]
    stats["tracks"] = int(n_tracks)

    rng = noise_generator(seed, scene.scene_index)
    u_hit = rng.random(n_tracks)
    u_frame = rng.random(n_tracks)
    hit = np.flatnonzero(u_hit < p)
    stats["hit"] = int(hit.shape[0])
    if hit.shape[0] == 0:
        stats["rows_changed"] = 0
        return out, stats

    # Each track's rows sorted by frame: rows_by_track[starts[k]:starts[k + 1]].
    rows_by_track = np.lexsort((frame, track_of_row))
    starts = np.searchsorted(track_of_row[rows_by_track], np.arange(n_tracks + 1))
    offsets = scene.agent_offsets
    locks = _Locks()
    next_fresh = int(max(int(uniq.max()), 0)) + 1

    def rows_in(track: int, first: int, last: int) -> np.ndarray:
        rows = rows_by_track[starts[track] : starts[track + 1]]
        fr = frame[rows]
        return rows[np.searchsorted(fr, first, "left") : np.searchsorted(fr, last, "right")]

    for k in hit.tolist():
        rows_k = rows_by_track[starts[k] : starts[k + 1]]
        n_k = rows_k.shape[0]
        if n_k < 2:
            stats["skipped_single_frame"] += 1
            continue
        j = 1 + min(int(u_frame[k] * (n_k - 1)), n_k - 2)
        row0 = int(rows_k[j])
        t_star = int(frame[row0])
        last = {"1": t_star, "2": t_star + 1, "N": n_frames - 1}[mode]
        if not locks.free(k, t_star, last):
            stats["skipped_locked"] += 1
            continue

        # Partner candidates: other agents of the same tracker class at t*, within the radius, free over the
        # affected frames; for mode 2 both agents must be present at t* + 1 as well.
        lo, hi = int(offsets[t_star]), int(offsets[t_star + 1])
        cand = np.arange(lo, hi)
        ok = (cls[cand] == cls[row0]) & (track_of_row[cand] != k)
        d2 = np.sum((xy[cand] - xy[row0]) ** 2, axis=1)
        ok &= d2 <= radius_m * radius_m
        if mode == "2":
            if t_star + 1 < n_frames and j + 1 < n_k and int(frame[rows_k[j + 1]]) == t_star + 1:
                nxt = track_of_row[int(offsets[t_star + 1]) : int(offsets[t_star + 2])]
                ok &= np.isin(track_of_row[cand], nxt)
            else:
                ok[:] = False
        partner = -1
        for i in np.flatnonzero(ok)[np.argsort(d2[ok], kind="stable")].tolist():
            m = int(track_of_row[cand[i]])
            if locks.free(m, t_star, last):
                partner = m
                break

        mine = rows_in(k, t_star, last)
        if partner >= 0:
            theirs = rows_in(partner, t_star, last)
            out[mine] = uniq[partner]
            out[theirs] = uniq[k]
            locks.lock(partner, t_star, last)
            stats["swapped"] += 1
        else:
            out[mine] = next_fresh
            next_fresh += 1
            stats["fresh"] += 1
        locks.lock(k, t_star, last)

    stats["rows_changed"] = int(np.count_nonzero(out != tid))
    return out, stats
