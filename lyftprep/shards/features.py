"""Write one shard's feature groups (identity-free, and per noise setting) from its scenes.

The shard's padded dims come from a cheap planning pass (no drawing), so the identity-free and the per-setting
groups of a shard always agree on them without reading each other. Each group is one zip file
(:mod:`lyftprep.shards.arrays`); the rows of the shard's Parquet tables come back as data frames.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import polars as pl

from lyftprep.features.compose import identity_diff
from lyftprep.features.config import FeatureParams
from lyftprep.features.index_deltas import narrowed, to_deltas
from lyftprep.features.label_bits import encode_block_list
from lyftprep.features.samples import (
    IdentityBlock,
    IdentitySample,
    SampleStructure,
    StaticSample,
    identity_block,
    sample_structures,
    static_samples,
)
from lyftprep.features.selection import in_l5kit_population, sample_frames
from lyftprep.features.trajectory_table import (
    FRAMES_LEN,
    agent_tracks,
    centroid_bytes,
    encode_block,
    max_block_agent_rows,
    max_block_rows,
    sample_blocks,
    scene_blocks,
    track_ranks,
)
from lyftprep.labels import short_label
from lyftprep.scene import Scene
from lyftprep.schemas.shards import AGENT_INDEX, AGENT_NOISE_INDEX, IDENTITY, SAMPLE_INDEX, STATIC
from lyftprep.shards.arrays import ArrayGroupWriter

LightStateFn = Callable[[Scene, int], np.ndarray]


@dataclass(frozen=True)
class ShardPlan:
    """Sample frames of each scene, the shard's padded dims, and each sample's structure (reused by settings)."""

    frames: tuple[np.ndarray, ...]
    dims: dict[str, int]
    structures: tuple[list[SampleStructure], ...] = ()
    light_states: tuple[list[np.ndarray], ...] = ()  # per scene, per sample: the packed traffic-light state
    blocks: tuple[list[int], ...] = ()  # per scene, the trajectory blocks its samples' windows touch
    agent_tracks: tuple[np.ndarray, ...] = ()  # per scene, its agent tracks (features.trajectory_table)

    @property
    def n_samples(self) -> int:
        return int(sum(f.size for f in self.frames))

    @property
    def n_blocks(self) -> int:
        return int(sum(len(b) for b in self.blocks))


def plan_shard(
    scenes: Sequence[Scene],
    params: FeatureParams,
    light_state: LightStateFn | None = None,
    chosen_frames: Sequence[np.ndarray] | None = None,
) -> ShardPlan:
    """Count agents, pool rows, boxes, slots and lit light groups of every sample (cheap: no rasters).

    ``chosen_frames``: per scene, its sample frames (a source's ``mask:``); default :func:`sample_frames`."""
    a_max = r_max = b_max = s_max = t_max = n_max = na_max = 1
    frames, structures, lights, blocks, agents = [], [], [], [], []
    for k, scene in enumerate(scenes):
        fr = sample_frames(scene.n_frames, params) if chosen_frames is None else chosen_frames[k]
        frames.append(fr)
        blocks.append(scene_blocks(scene.n_frames, fr, params.history_steps, params.future_steps))
        n_max = max(n_max, max_block_rows(scene, blocks[-1]))
        st = sample_structures(scene, params, fr)
        structures.append(st)
        ranks, n_tracks = track_ranks(scene)
        agents.append(agent_tracks(ranks, n_tracks, [s.rows for s in st]))
        na_max = max(na_max, max_block_agent_rows(scene, blocks[-1], ranks, agents[-1]))
        tl = [_light_state(light_state, scene, int(t)) for t in fr]
        lights.append(tl)
        for s, state in zip(st, tl):
            a_max = max(a_max, s.rows.size)
            r_max = max(r_max, int(s.pool_offsets[-1]))
            b_max = max(b_max, s.boxes.step.size)
            s_max = max(s_max, s.boxes.n_slots)
            t_max = max(t_max, state.size)
    w, h = params.raster_size_px
    p = params.history_steps
    dims = {
        "A": a_max,
        "R": r_max,
        "B": b_max,
        "S": s_max,
        "T": t_max,
        "P": p,
        "F": params.future_steps,
        "H": h,
        "W": w,
        "BH": FRAMES_LEN,
        "N": n_max,
        "NA": na_max,
        "XYB": centroid_bytes(scenes),  # not an axis: the bytes of a stored centroid coordinate (dtype "centroid")
    }
    return ShardPlan(tuple(frames), dims, tuple(structures), tuple(lights), tuple(blocks), tuple(agents))


def _light_state(fn: LightStateFn | None, scene: Scene, t: int) -> np.ndarray:
    return np.asarray(fn(scene, t) if fn is not None else np.zeros(0), dtype=np.int32)


def shard_identities(
    scenes: Sequence[Scene], track_ids: Sequence[np.ndarray], params: FeatureParams, plan: ShardPlan
) -> IdentityBlock:
    """The identity part of every sample of the shard under one set of identities (scene blocks concatenated)."""
    blocks = [identity_block(sc, ids, params, st) for sc, ids, st in zip(scenes, track_ids, plan.structures)]
    if not blocks:
        p = params.history_steps
        zero = np.zeros(1, dtype=np.int64)
        return IdentityBlock(np.zeros((0, p), np.int32), np.zeros(0, np.int32), zero, zero)
    return IdentityBlock(
        history_index=np.concatenate([b.history_index for b in blocks]),
        box_link=np.concatenate([b.box_link for b in blocks]),
        agent_offsets=_join_offsets([b.agent_offsets for b in blocks]),
        box_offsets=_join_offsets([b.box_offsets for b in blocks]),
    )


def _join_offsets(parts: list[np.ndarray]) -> np.ndarray:
    out, base = [np.zeros(1, dtype=np.int64)], 0
    for o in parts:
        out.append(o[1:] + base)
        base += int(o[-1])
    return np.concatenate(out)


def true_identities(scenes: Sequence[Scene], params: FeatureParams, plan: ShardPlan) -> IdentityBlock:
    """Every sample's identity part under the dataset's identities: stored in the static group, and what each
    noise setting's group stores its differences from (and "switched" is measured against)."""
    return shard_identities(scenes, [s.track_id for s in scenes], params, plan)


def _split_diff(setting: np.ndarray, truth: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    """:func:`identity_diff` of every sample at once: the shard's concatenated entries (sample ``i`` owns flat
    entries ``offsets[i]:offsets[i+1]``) compared in one pass, positions made sample-relative."""
    d = identity_diff(setting, truth)
    at = d[:, 0].astype(np.int64) - 1
    cut = np.searchsorted(at, offsets)
    owner = np.repeat(np.arange(offsets.size - 1), np.diff(cut))
    d[:, 0] = at - offsets[owner] + 1
    return np.split(d, cut[1:-1])


def _static_arrays(
    s: StaticSample, tl_state: np.ndarray, truth: IdentitySample, index_dtype: np.dtype, trajectory: np.ndarray
) -> dict[str, np.ndarray]:
    """One sample's static arrays as stored: label blocks as bit rows (:mod:`lyftprep.features.label_bits`),
    boxes and history indices as first differences in ``index_dtype`` (:mod:`lyftprep.features.index_deltas`),
    pool and targets as the sample's place in the shard's trajectory blocks
    (:mod:`lyftprep.features.trajectory_table`)."""
    agents = np.column_stack([s.xy, s.yaw, s.extent, s.speed_mps, s.nn_dist_m]).astype(np.float32)
    ids = np.column_stack(
        [s.agent_row, s.track_id, s.label.astype(np.int64), s.cell.astype(np.int64), s.cell_rank.astype(np.int64)]
    ).astype(np.int64)
    boxes = np.column_stack([s.box_step.astype(np.int32), s.box_slot, s.box_pool]).astype(np.int32)
    ego = np.column_stack([s.ego_xy, s.ego_avail.astype(np.float32)]).astype(np.float32)
    steps, slots, bits = encode_block_list(s.label_block_numbers, s.label_blocks)
    return {
        "label_steps": steps,  # modular: the writer's cast to the stored dtype wraps as the reader's sum does
        "label_slots": slots,
        "label_bits": bits,
        "agents": agents.reshape(-1, 7),
        "agent_ids": ids.reshape(-1, 6),
        "boxes": to_deltas(boxes.reshape(-1, 3), 0, index_dtype),
        "ego": ego,
        "tl_state": tl_state,
        "history_index": to_deltas(truth.history_index, 1, index_dtype),
        "box_link": narrowed(truth.box_link, index_dtype),
        "trajectory": trajectory,  # pool and targets: rebuilt from the blocks (features.trajectory_table)
    }


def write_static_shard(
    path: str,
    scenes: Sequence[Scene],
    params: FeatureParams,
    split: str,
    shard: str,
    plan: ShardPlan,
    truth: IdentityBlock | None = None,
    store_index: int = 0,
) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Write the identity-free group to the zip file ``path``; return (sample rows, agent rows).

    ``plan`` comes from :func:`plan_shard` (with the light-state function); ``truth``
    (:func:`true_identities`) is computed when not given. Row ``offset`` is the sample's position in the shard.
    """
    truth = truth if truth is not None else true_identities(scenes, params, plan)
    writer = ArrayGroupWriter(STATIC, plan.n_samples, plan.dims, plan.n_blocks)
    samples: dict[str, list] = {c: [] for c in SAMPLE_INDEX.names if c not in _INDEX_ONLY}
    agents: dict[str, list] = {c: [] for c in AGENT_INDEX.names if c != "sample_id"}
    agents["offset"] = []
    offset = first_block = 0
    p, f = params.history_steps, params.future_steps
    for scene, frames, lights, blocks, agent in zip(
        scenes, plan.frames, plan.light_states, plan.blocks, plan.agent_tracks, strict=True
    ):
        ranks, n_tracks = track_ranks(scene)
        for j in blocks:
            writer.add_block(encode_block(scene, j, ranks, n_tracks, agent))
        for s, tl in zip(static_samples(scene, params, frames, reuse_labels=True), lights):
            b, nb = sample_blocks(s.frame_index, scene.n_frames, p, f, blocks)
            trajectory = np.array([first_block + b, nb], dtype=np.int32)
            writer.add(_static_arrays(s, tl, truth.sample(offset), writer.dtype("boxes"), trajectory))
            t = s.frame_index
            a = s.agent_row.size
            samples["store_index"].append(store_index)
            samples["scene_index"].append(scene.scene_index)
            samples["frame_index"].append(t)
            samples["timestamp"].append(s.timestamp_ns)
            samples["split"].append(split)
            samples["shard"].append(shard)
            samples["offset"].append(offset)
            samples["n_agents"].append(a)
            samples["n_pool"].append(s.pool_xy.shape[0])
            samples["n_boxes"].append(s.box_step.size)
            samples["n_slots"].append(s.n_slots)
            samples["n_lights"].append(int(tl.size))
            samples["pool_offsets"].append(s.pool_offsets.astype(np.int32).tolist())
            samples["world_from_bev"].append(s.world_from_bev.reshape(-1).tolist())
            samples["ego_x_m"].append(float(scene.ego_translation_m[t, 0]))
            samples["ego_y_m"].append(float(scene.ego_translation_m[t, 1]))
            samples["ego_yaw_rad"].append(float(scene.ego_yaw_rad[t]))
            dt = (scene.timestamp_ns[t] - scene.timestamp_ns[t - 1]) * 1e-9 if t > 0 else 0.0
            speed = (
                float(np.linalg.norm(scene.ego_translation_m[t, :2] - scene.ego_translation_m[t - 1, :2]) / dt)
                if t > 0 and dt > 0
                else None
            )
            samples["ego_speed_mps"].append(speed)
            agents["store_index"].extend([store_index] * a)
            agents["scene_index"].extend([scene.scene_index] * a)
            agents["frame_index"].extend([t] * a)
            agents["timestamp"].extend([s.timestamp_ns] * a)
            agents["split"].extend([split] * a)
            agents["offset"].extend([offset] * a)
            agents["agent_index"].extend(range(a))
            agents["agent_row"].extend((s.agent_row + scene.agent_row0).tolist())
            agents["track_id"].extend(s.track_id.tolist())
            agents["label"].extend(short_label(int(v)) for v in s.label)
            agents["x_m"].extend(s.xy[:, 0].tolist())
            agents["y_m"].extend(s.xy[:, 1].tolist())
            agents["dist_to_ego_m"].extend(np.linalg.norm(s.xy, axis=1).tolist())
            agents["speed_mps"].extend(None if np.isnan(v) else float(v) for v in s.speed_mps)
            agents["nn_dist_m"].extend(None if np.isnan(v) else float(v) for v in s.nn_dist_m)
            agents["cell_row"].extend(s.cell[:, 0].tolist())
            agents["cell_col"].extend(s.cell[:, 1].tolist())
            agents["cell_rank"].extend(s.cell_rank.tolist())
            agents["future_steps"].extend(s.targets_avail.sum(axis=1).tolist())
            agents["history_steps_true"].extend([0] * a)  # filled from the dataset-identity pass below
            agents["l5kit_past"].extend(s.l5kit_mask[:, 0].tolist())
            agents["l5kit_future"].extend(s.l5kit_mask[:, 1].tolist())
            agents["l5kit_agent"].extend(in_l5kit_population(s.l5kit_mask).tolist())
            offset += 1
        first_block += len(blocks)
    writer.finish(path)
    agents["history_steps_true"] = (truth.history_index >= 0).sum(axis=1)
    sample_schema = {k: v for k, v in SAMPLE_INDEX.polars_schema().items() if k not in _INDEX_ONLY}
    agent_schema = {k: v for k, v in AGENT_INDEX.polars_schema().items() if k != "sample_id"}
    agent_schema["offset"] = pl.Int32
    return pl.DataFrame(samples, schema=sample_schema), pl.DataFrame(agents, schema=agent_schema)


# sample-index columns the index stage adds (they depend on the whole source, not on one shard)
_INDEX_ONLY = ("sample_id", "shard_index")


def write_identity_shard(
    path: str,
    scenes: Sequence[Scene],
    track_ids: Sequence[np.ndarray],
    params: FeatureParams,
    plan: ShardPlan,
    truth: IdentityBlock | None = None,
) -> pl.DataFrame:
    """Write one noise setting's group to the zip file ``path`` (its differences from the dataset identities);
    return its per-agent index rows.

    ``truth``: :func:`true_identities` of the shard, computed once and shared by all settings.
    """
    truth = truth if truth is not None else true_identities(scenes, params, plan)
    block = shard_identities(scenes, track_ids, params, plan)
    writer = ArrayGroupWriter(IDENTITY, plan.n_samples, plan.dims)
    p = params.history_steps
    history = _split_diff(block.history_index, truth.history_index, block.agent_offsets * p)
    boxes = _split_diff(block.box_link, truth.box_link, block.box_offsets)
    for i in range(plan.n_samples):
        box = boxes[i].copy()
        box[:, 0] *= -1  # box links' positions are negative: -(1 + box)
        writer.add({"diff": np.concatenate([history[i], box])})
    writer.finish(path)
    hi = block.history_index
    n_agents = np.diff(block.agent_offsets)
    first = np.repeat(block.agent_offsets[:-1], n_agents)
    schema = {k: v for k, v in AGENT_NOISE_INDEX.polars_schema().items() if k != "sample_id"}
    schema["offset"] = pl.Int32
    return pl.DataFrame(
        {
            "offset": np.repeat(np.arange(n_agents.size, dtype=np.int32), n_agents),
            "agent_index": (np.arange(hi.shape[0]) - first).astype(np.int32),
            "history_steps": (hi >= 0).sum(axis=1).astype(np.int16),
            # a different row (another track, or none) at any step than the dataset identities give
            "history_switched": (hi != truth.history_index).any(axis=1),
        },
        schema=schema,
    )
