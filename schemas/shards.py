"""Declarations of every shard lyftprep writes: one place that writers, readers and the pipeline share.

A per-sample tensor is a zarr 3 array of shape ``(n_samples, *inner)``: one inner chunk per sample (zstd), all
the chunks of a shard's samples in one zarr shard (the sharding codec), and all the arrays of a group in one
uncompressed zip file (a zarr 3 group that ``zarr.storage.ZipStore`` opens), so a shard of thousands of samples
is one file per group and a sample is one ranged read per array. Ragged dimensions (agents ``A``, pool rows
``R``, boxes ``B``, slots ``S``, lit light groups ``T``, label rows ``L``) are padded to the shard's maximum;
the true counts are columns of the sample index (``L``'s: the non-zero ``label_slots``). Tables are
Parquet (zstd).
See ``README.md`` here for the layout in words; bump a group's ``version`` whenever its bytes change meaning.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class ArrayField:
    """One per-sample array: ``dims`` names the inner axes (symbols resolved per shard, or integers)."""

    name: str
    dtype: str
    dims: tuple[str | int, ...]
    doc: str
    columns: tuple[str, ...] = ()  # names of the last axis' entries, for packed records
    # what the leading axis counts: "sample" (one chunk per sample) or "block" (one chunk per trajectory block of
    # frames, lyftprep.features.trajectory_table: the rows that consecutive samples share, stored once)
    per: str = "sample"


@dataclass(frozen=True)
class ColumnField:
    """One Parquet column."""

    name: str
    dtype: str  # a polars dtype name: Int64, Int32, Int16, Int8, UInt32, Float64, Float32, Boolean, String, List(...)
    doc: str
    nullable: bool = False


@dataclass(frozen=True)
class ArrayGroup:
    name: str
    version: int
    arrays: tuple[ArrayField, ...]
    doc: str

    def field(self, name: str) -> ArrayField:
        for f in self.arrays:
            if f.name == name:
                return f
        raise KeyError(name)


@dataclass(frozen=True)
class Table:
    name: str
    version: int
    columns: tuple[ColumnField, ...]
    doc: str
    sort_by: tuple[str, ...] = field(default_factory=tuple)
    # integer columns that run in order or in small steps (ids, rows, frames, counts): written with Parquet's
    # DELTA_BINARY_PACKED encoding, which stores them in ~0 bytes a row where dictionary + zstd took ~1.6 (the
    # tracks table's agent_row); lyftprep.pipeline.parquet writes every table
    delta_columns: tuple[str, ...] = field(default_factory=tuple)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.columns]

    def polars_schema(self) -> dict:
        """{column: polars dtype} as declared (what writers cast to and readers expect)."""
        import polars as pl

        simple = {
            "Int64": pl.Int64, "Int32": pl.Int32, "Int16": pl.Int16, "Int8": pl.Int8, "UInt32": pl.UInt32,
            "Float64": pl.Float64, "Float32": pl.Float32, "Boolean": pl.Boolean, "String": pl.String,
            "List(Int32)": pl.List(pl.Int32), "List(Float64)": pl.List(pl.Float64),
        }  # fmt: skip
        return {c.name: simple[c.dtype] for c in self.columns}


AGENT_FLOAT_COLUMNS = ("x_m", "y_m", "yaw_rad", "length_m", "width_m", "speed_mps", "nn_dist_m")
AGENT_INT_COLUMNS = ("agent_row", "track_id", "label", "cell_row", "cell_col", "cell_rank")
BOX_COLUMNS = ("step", "slot", "pool_index")
EGO_COLUMNS = ("x_m", "y_m", "avail")
TRAJECTORY_COLUMNS = ("first_block", "n_blocks")
TRAJECTORY_HEADER_COLUMNS = ("scene_index", "first_frame", "first_row", "n_tracks")
# a trajectory block's agent-track rows (traj_agents): the float32 world yaw's bits, the dataset track's dense
# rank, the row's place in the block
TRAJECTORY_AGENT_COLUMNS = ("yaw_bits", "track", "row")

# Identity-free tensors of every sample of a shard (written once per source, whatever the noise settings).
STATIC = ArrayGroup(
    name="static",
    version=7,
    doc="identity-free per-sample tensors",
    arrays=(
        ArrayField(
            "label_steps",
            "block_number",  # uint16 while P * Hb * Wb < 65,535 (the study's 11 x 32 x 32 = 11,264), else int32
            ("L",),
            "the (P, H, W) label stack's non-empty 16 x 16 blocks as rows (lyftprep.features.label_bits): rows "
            "0 .. n-1 one per block in ascending block number k * Hb * Wb + block row * Wb + block col (Hb, Wb = "
            "ceil(H / 16), ceil(W / 16)), then one per further slot of a block holding several, ascending; first "
            "differences of 1 + each row's block number, modular in the dtype (the running sum ascends strictly "
            "over the block rows); 0 pads the shard's L",
        ),
        ArrayField(
            "label_slots",
            "label",  # uint8, or uint16 when a shard has a sample with more than 255 slots
            ("L",),
            "each row's slot (>= 1): a block row's is the block's greatest slot, a further row's another slot of "
            "the block; per history step k (frame t-k) the stack holds the slot of the box covering each pixel "
            "(0: none), drawn with the present frame's raster_from_world; 0 pads (so the rows are the non-zero "
            "entries)",
        ),
        ArrayField(
            "label_bits",
            "uint8",
            ("L", 32),
            "each row's pixels of its block holding its slot, 16 x 16 row-major as np.packbits bits; a block is "
            "the sum of its rows' bits times their slots (the rows of a block are disjoint); blocks not stored "
            "are all 0",
        ),
        ArrayField(
            "agents",
            "float32",
            ("A", len(AGENT_FLOAT_COLUMNS)),
            "agents at t: BEV position, BEV heading, (length, width), present speed (NaN: no past), nearest "
            "neighbour distance (NaN: alone)",
            AGENT_FLOAT_COLUMNS,
        ),
        ArrayField(
            "agent_ids",
            "int64",
            ("A", len(AGENT_INT_COLUMNS)),
            "agents at t: scene-relative agent row (what finds its trajectory rows), dataset track id, arg-max "
            "label, output-grid (row, col), rank in the cell by distance to its centre (0 = the cell's agent)",
            AGENT_INT_COLUMNS,
        ),
        ArrayField(
            "boxes",
            "pool_index",  # int16 while the shard's pool rows, slots and steps fit it, else int32
            ("B", len(BOX_COLUMNS)),
            "every box drawn in labels: history step, slot, pool index of its row (-2: the AV); stored as first "
            "differences along the boxes, modular in the dtype (a running sum gives the values; "
            "lyftprep.features.index_deltas)",
            BOX_COLUMNS,
        ),
        ArrayField(
            "ego", "float32", ("P", len(EGO_COLUMNS)), "the AV's BEV position at t-k and its availability", EGO_COLUMNS
        ),
        ArrayField(
            "history_index",
            "pool_index",
            ("A", "P"),
            "pool index of agent a's row at t-k under the dataset's identities (-1: absent): what every noise "
            "setting's diff edits; stored as first differences along the steps k, modular in the dtype (a running "
            "sum gives the values; lyftprep.features.index_deltas)",
        ),
        ArrayField(
            "box_link",
            "pool_index",
            ("B",),
            "pool index (step 0) of the row at t holding the box's dataset identity (-1: absent at t, -2: the AV): "
            "what every noise setting's diff edits",
        ),
        ArrayField(
            "tl_state",
            "int32",
            ("T",),
            "traffic-light state for the map crop: group * 4 + colour code of every lit group, sorted, 0-padded "
            "(schemas/MAP.md)",
        ),
        ArrayField(
            "trajectory",
            "int32",
            (len(TRAJECTORY_COLUMNS),),
            "where the sample's rows lie in the trajectory blocks below: the first block holding frame "
            "max(0, t-P+1) and the number of consecutive blocks up to frame t+F (or the scene's end); the pool "
            "(BEV positions of every agent row of frames t … t-P+1) and the targets are rebuilt from them on read",
            TRAJECTORY_COLUMNS,
        ),
        # trajectory blocks: the agent rows of 16 consecutive frames of one scene (frames some sample's window
        # covers), in storage order, in two parts that a sample reads apart (lyftprep.features.trajectory_table);
        # one chunk per block
        ArrayField(
            "traj_frames",
            "int64",
            ("BH",),
            "the block: its scene, first scene-relative frame, the scene-relative agent row of its first row and the "
            "scene's number of dataset tracks (TRAJECTORY_HEADER_COLUMNS), then the agent rows of each of its 16 "
            "frames, then the agent-track rows (traj_agents) of each (0 past the scene's end)",
            per="block",
        ),
        ArrayField(
            "traj_xy",
            "centroid",  # float32 where every centroid of the shard's blocks is one exactly (Lyft's are), else float64
            (2, "N"),
            "world centroid x (first row), y (second) of every row of the block in storage order: what the pool is "
            "transformed from, bit for bit, as float64 (read for a sample's pool frames t-P+1 … t only); 0 pads",
            per="block",
        ),
        ArrayField(
            "traj_agent_xy",
            "centroid",
            (2, "NA"),
            "world centroid x (first row), y (second) of the block's rows of the agent tracks (the dataset tracks "
            "that are an agent of some sample of the scene), in (frame, track rank) order, storage order among "
            "equals: what the targets are computed from, bit for bit (read for frames t … t+F); 0 pads",
            per="block",
        ),
        ArrayField(
            "traj_agents",
            "int32",
            (len(TRAJECTORY_AGENT_COLUMNS), "NA"),
            "the same rows (traj_agent_xy's order: the reader's lookup keys come sorted): the bits of the float32 "
            "world yaw, the track's dense rank in the scene (what finds a track's future rows) and the row's place "
            "in the block; 0 pads",
            TRAJECTORY_AGENT_COLUMNS,
            per="block",
        ),
    ),
)

DIFF_COLUMNS = ("position", "pool_index")

# Identity-dependent indices of every sample of a shard, one group per noise setting: only where the setting's
# identities give another pool row than the dataset's (the static group's history_index / box_link), so a setting
# that switches a handful of tracks stores a handful of entries, not a copy of every index.
IDENTITY = ArrayGroup(
    name="identity",
    version=2,
    doc="per noise setting: where its pool indices differ from the dataset identities' (static group)",
    arrays=(
        ArrayField(
            "diff",
            "int32",
            ("D", len(DIFF_COLUMNS)),
            "(position, pool index) of every entry where the setting's identities give another row than the "
            "static group's: position 1 + a * P + k for history_index (agent a, step k; -1: absent), "
            "-(1 + box) for box_link (-1: absent at t); history entries ascending, then box entries; (0, 0) pads "
            "the shard's D (one array, so a sample with no difference writes no chunk: its shard-index entry is empty, "
            "read as zeros)",
            DIFF_COLUMNS,
        ),
    ),
)

SEEN_COLUMNS = ("speed_mps", "nn_dist_m")

# A detection-noise setting's per-sample group (issue 26): what its noisy detections change in the inputs and
# cannot be recomputed cheaply from its per-shard detections table (DETECTIONS: the noisy pool, the boxes' pool
# indices, links and the agents' history are computed from it at load): the label blocks as differences from the
# static group, the boxes' slots, what each agent's detection shows. Agents and targets stay the static group's
# (pipelines/PROTOCOL.md). v2: the changed blocks as label-bit rows (changed_steps / changed_slots / changed_bits)
# instead of v1's block numbers and raw 16 x 16 slots (block_changes / changed_blocks), and the agents' history
# stored (history_index) rather than computed at load.
DETECTION = ArrayGroup(
    name="detections",
    version=2,
    doc="per detection-noise setting: its boxes' slots, its agents' present detections, its changed label blocks",
    arrays=(
        ArrayField(
            "counts", "int32", (3,), "boxes B', highest slot, changed label blocks", ("n_boxes", "n_slots", "n_changed")
        ),
        ArrayField(
            "box_slot",
            "int16",
            ("BD",),
            "slot of every box drawn in the noisy labels, in the order the window index gives them (per history "
            "step the AV's, then the step's noisy rows passing the filter: lyftprep.shards.detections); slots "
            "number the union of the static window's dataset ids and the noisy rows' ids, so a missed or moved "
            "box keeps its static slot. Boxes' pool indices and box links are not stored: the track-based "
            "reader computes them from the setting's detections table with the build's function",
        ),
        ArrayField(
            "history_index",
            "int16",
            ("A", "P"),
            "noisy-pool index of agent a's row at t-k, followed from its detection shown at t by the setting's "
            "identities (-1: absent; the window index's, lyftprep.shards.detections): stored so the track-free and "
            "hybrid readers need not compute the window index; first differences along the steps k, modular",
        ),
        ArrayField(
            "present",
            "int8",
            ("A",),
            "how many noisy rows of frame t are the agent's own present detection (0: missing, >1: duplicated)",
        ),
        ArrayField(
            "seen",
            "float32",
            ("A", len(SEEN_COLUMNS)),
            "present speed along the setting's identities and nearest-neighbour distance among the noisy "
            "detections at t, of each agent's present detection (NaN: none)",
            SEEN_COLUMNS,
        ),
        ArrayField(
            "changed_steps",
            "block_number",
            ("LD",),
            "the label blocks whose content differs from the static group's, as rows (lyftprep.features."
            "label_bits, as label_steps): rows 0 .. n-1 one per changed block in ascending block number, then one "
            "per further slot of a changed block holding several; first differences of 1 + each row's block "
            "number, modular in the dtype; 0 pads the shard's LD",
        ),
        ArrayField(
            "changed_slots",
            "label",
            ("LD",),
            "each row's slot (>= 1; as label_slots): a changed block that empties under the setting is one row of "
            "slot 1 and no bits; 0 pads",
        ),
        ArrayField(
            "changed_bits",
            "uint8",
            ("LD", 32),
            "each row's pixels of its changed block holding its slot (as label_bits): the block's new contents "
            "are the sum of its rows' bits times their slots",
        ),
    ),
)

SAMPLE_INDEX = Table(
    name="samples",
    version=2,
    doc="one row per sample (frame): keys, transforms, counts, and where its tensors are",
    sort_by=("scene_index", "frame_index"),
    delta_columns=(
        *("sample_id", "store_index", "scene_index", "frame_index", "timestamp", "shard_index", "offset"),
        *("n_agents", "n_pool", "n_boxes", "n_slots"),  # counts change little from frame to frame
    ),
    columns=(
        ColumnField("sample_id", "Int64", "position in the source's sample order (store, scene, frame)"),
        ColumnField("store_index", "Int16", "the source's store (position in its `store` list; 0 for one store)"),
        ColumnField("scene_index", "Int32", "scene in its store"),
        ColumnField("frame_index", "Int32", "scene-relative frame t"),
        ColumnField("timestamp", "Int64", "frame timestamp, ns"),
        ColumnField("split", "String", "the source's split (train, validation, …)"),
        ColumnField("shard", "String", "shard key (the stages' files are named after it)"),
        ColumnField("shard_index", "Int32", "position of the shard in the index's shard table"),
        ColumnField("offset", "Int32", "position of the sample inside the shard"),
        ColumnField("n_agents", "Int32", "agents A"),
        ColumnField("n_pool", "Int32", "pool rows R"),
        ColumnField("n_boxes", "Int32", "boxes B"),
        ColumnField("n_slots", "Int32", "highest slot number in labels"),
        ColumnField("n_lights", "Int32", "lit light groups T (entries of tl_state)"),
        ColumnField("pool_offsets", "List(Int32)", "P + 1 offsets of each history step's rows in pool_xy"),
        ColumnField("world_from_bev", "List(Float64)", "3 × 3, row-major"),
        ColumnField("ego_x_m", "Float64", "AV world position"),
        ColumnField("ego_y_m", "Float64", "AV world position"),
        ColumnField("ego_yaw_rad", "Float64", "AV world heading"),
        ColumnField("ego_speed_mps", "Float32", "AV speed over the last step", nullable=True),
    ),
)

AGENT_INDEX = Table(
    name="agents",
    version=2,
    doc="one row per (sample, agent): the columns catalog queries filter on",
    sort_by=("scene_index", "frame_index", "agent_index"),
    # "offset": the shard's own table's sample position, which the index turns into sample_id
    delta_columns=("sample_id", "store_index", "scene_index", "frame_index", "timestamp", "agent_row", "offset"),
    columns=(
        ColumnField("sample_id", "Int64", "the sample's row in the sample index"),
        ColumnField("store_index", "Int16", "the source's store"),
        ColumnField("scene_index", "Int32", "scene"),
        ColumnField("frame_index", "Int32", "scene-relative frame t"),
        ColumnField("timestamp", "Int64", "ns"),
        ColumnField("split", "String", "source split"),
        ColumnField("agent_index", "Int32", "position of the agent in the sample (its row in the sample's arrays)"),
        ColumnField("agent_row", "Int64", "global row in the store's agents array"),
        ColumnField("track_id", "Int64", "dataset track id"),
        ColumnField("label", "String", "arg-max perception label (CAR, PEDESTRIAN, …)"),
        ColumnField("x_m", "Float32", "BEV position"),
        ColumnField("y_m", "Float32", "BEV position"),
        ColumnField("dist_to_ego_m", "Float32", "distance to the AV"),
        ColumnField("speed_mps", "Float32", "present speed from dataset identities (null: no past)", nullable=True),
        ColumnField(
            "nn_dist_m", "Float32", "distance to the nearest other agent or the AV at t (null: alone)", nullable=True
        ),
        ColumnField("cell_row", "Int16", "output-grid row"),
        ColumnField("cell_col", "Int16", "output-grid column"),
        ColumnField("cell_rank", "Int16", "0 for the agent that owns its cell"),
        ColumnField("future_steps", "Int16", "available future steps (of F)"),
        ColumnField("history_steps_true", "Int16", "available history steps under dataset identities (of P)"),
        ColumnField("l5kit_past", "UInt32", "l5kit agents_mask: consecutive valid frames before"),
        ColumnField("l5kit_future", "UInt32", "l5kit agents_mask: consecutive valid frames after"),
        ColumnField("l5kit_agent", "Boolean", "in l5kit's AgentDataset population (past >= 10, future >= 1)"),
    ),
)

# Per-setting additions to the agent index (joined on sample_id, agent_index by Catalog.agents).
AGENT_NOISE_INDEX = Table(
    name="agents_noise",
    version=1,
    doc="per noise setting and (sample, agent): how the setting's identities changed its history",
    sort_by=("sample_id", "agent_index"),
    delta_columns=("sample_id", "offset"),
    columns=(
        ColumnField("sample_id", "Int64", "sample"),
        ColumnField("agent_index", "Int32", "agent in the sample"),
        ColumnField("history_steps", "Int16", "available history steps under the setting's identities"),
        ColumnField("history_switched", "Boolean", "some history step comes from another dataset track (or none)"),
    ),
)

# The dataset's side of every agent row: what the tracks table holds for every setting alike.
_TRACK_ROW_COLUMNS = (
    ColumnField("store_index", "Int16", "the source's store"),
    ColumnField("scene_index", "Int32", "scene"),
    ColumnField("frame_index", "Int32", "scene-relative frame"),
    ColumnField("agent_row", "Int64", "global row in agents"),
    ColumnField("track_id_true", "Int64", "dataset id"),
)

# The tracks table as readers get it (Catalog.tracks; TRACKS.md). Version 3: stored as two tables, rebuilt on
# read (lyftprep.tracking.table.apply_tracks_diff): the dataset's rows once per shard (TRACK_ROWS, the static
# stage) and, per setting, only the rows where it differs from them (TRACKS_DIFF).
TRACKS = Table(
    name="tracks",
    version=3,
    doc="one row per agent row of the scenes: the identity a noise setting gives it (as read: rebuilt from "
    "track_rows and the setting's tracks_diff)",
    sort_by=("store_index", "scene_index", "agent_row"),
    columns=(
        *_TRACK_ROW_COLUMNS,
        ColumnField("track_id", "Int64", "the setting's id"),
        ColumnField("confirmed", "Boolean", "the tracker reports it (always true for synthetic settings)"),
    ),
)

TRACK_ROWS = Table(
    name="track_rows",
    version=1,
    doc="per shard (static stage, `<shard>.<fp>.track_rows.parquet`), one row per agent row of its scenes: the "
    "dataset identities every setting's tracks_diff differs from",
    sort_by=("scene_index", "agent_row"),
    delta_columns=("frame_index", "agent_row"),
    columns=_TRACK_ROW_COLUMNS,
)

TRACKS_DIFF = Table(
    name="tracks_diff",
    version=TRACKS.version,
    doc="per shard and noise setting (`noise/<setting>/<shard>.<fp>.tracks.parquet`): only the agent rows whose "
    "setting id differs from the dataset's or that are unconfirmed; every other row has track_id = "
    "track_id_true, confirmed",
    sort_by=("agent_row",),
    delta_columns=("agent_row", "track_id"),  # a tracker's ids rise through a scene
    columns=(
        ColumnField("agent_row", "Int64", "global row in agents (one store per shard: unique in the shard)"),
        ColumnField("track_id", "Int64", "the setting's id"),
        ColumnField("confirmed", "Boolean", "the tracker reports it (bit-packed; false runs for trackers only)"),
    ),
)

# One detection-noise setting's noisy rows of a shard's scenes (per shard, written by its tracks stage as its
# tracks.parquet): the tracks table's columns, then the boxes the setting reports. Stored once per shard, not per
# sample: a sample's noisy pool (frames t … t − P + 1) is gathered from it at load.
DETECTIONS = Table(
    name="detection_rows",
    version=1,
    doc="one row per noisy detection of the scenes: its source row, identity and box",
    sort_by=("store_index", "scene_index", "frame_index"),
    delta_columns=("frame_index", "agent_row"),  # its float columns byte-stream-split, as every table's
    columns=(
        *TRACKS.columns[:3],
        ColumnField("agent_row", "Int64", "global row in agents of the row it was made from (-1: a false positive)"),
        ColumnField("track_id_true", "Int64", "dataset id of that row (-1: a false positive)"),
        *TRACKS.columns[5:],  # track_id, confirmed
        ColumnField("x_m", "Float64", "world centroid"),
        ColumnField("y_m", "Float64", "world centroid"),
        ColumnField("label_pass", "Boolean", "passes the label filter (drawn, scored as a detection)"),
    ),
)

AGENT_DETECTION_INDEX = Table(
    name="agents_detection",
    version=1,
    doc="per detection-noise setting and (sample, agent): what its noisy detections show of the agent",
    sort_by=("sample_id", "agent_index"),
    columns=(
        *AGENT_NOISE_INDEX.columns,
        ColumnField("present_detections", "Int16", "the agent's own detections at t (0: missing, 2+: duplicated)"),
        ColumnField("seen_speed_mps", "Float32", "present speed of its detection (null: none, or no past)", True),
        ColumnField("seen_nn_dist_m", "Float32", "nearest-neighbour distance among the detections (null)", True),
    ),
)

# What a sample reader keeps in memory per sample: a flat record (no Python object per sample), written beside
# the sample index by the index stage and memory-mapped by readers, so DataLoader workers share its pages.
# world_from_bev is rebuilt from the ego pose (the same function built it); the rest locates the sample's chunks.
READER_RECORD = (
    ("scene_index", "<i4"),
    ("frame_index", "<i4"),
    ("timestamp", "<i8"),
    ("shard_index", "<i4"),
    ("offset", "<i4"),
    ("n_agents", "<i4"),
    ("n_pool", "<i4"),
    ("n_boxes", "<i4"),
    ("n_slots", "<i4"),
    ("n_lights", "<i4"),
    ("store_index", "<i2"),
    ("_pad", "<i2"),
    ("ego_x_m", "<f8"),
    ("ego_y_m", "<f8"),
    ("ego_yaw_rad", "<f8"),
)
READER_VERSION = 1

ARRAY_GROUPS = {g.name: g for g in (STATIC, IDENTITY, DETECTION)}
# recorded in every index.json: a reader refuses an index whose shards hold another layout (and names the rebuild):
# the array groups' versions and the tracks tables' (stored per shard, read through the noise index)
GROUP_VERSIONS = {g.name: g.version for g in ARRAY_GROUPS.values()} | {
    t.name: t.version for t in (TRACKS, TRACK_ROWS, DETECTIONS)
}
TABLES = {
    t.name: t
    for t in (SAMPLE_INDEX, AGENT_INDEX, AGENT_NOISE_INDEX, TRACKS, TRACK_ROWS, TRACKS_DIFF, DETECTIONS,
              AGENT_DETECTION_INDEX)
}  # fmt: skip
