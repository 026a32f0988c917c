"""``ShardDataset``: the catalog's samples as torch tensors, and ``collate`` (agent padding with a mask).

A thin wrapper over the torch-free :class:`~lyftprep.shards.samples.SampleReader`: all composition is done there;
here arrays become tensors and an optional catalog query selects samples and marks agents.

Query semantics (``query=``): an SQL ``WHERE`` over the agent index (``Catalog.query``). A sample is kept iff at
least one of its agents matches; each kept sample carries ``agents_selected`` (A,) bool marking the matching
agents, so a loss or metric can be restricted to them. ``subsets={name: expr}`` adds one (A,) bool mask
``subset_<name>`` per expression without dropping samples (evaluation on several subsets in one pass).

Worker safety: the dataset holds only the reader (which reopens its files lazily in each process) and plain
numpy lookup tables, so it pickles into ``DataLoader`` workers (fork or spawn) with no shared global state.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import polars as pl
import torch

from lyftprep.shards.samples import SampleReader

# Per-agent keys (leading axis A): padded by ``collate``.
AGENT_KEYS = (
    "agents_xy",
    "agents_yaw",
    "agents_extent",
    "agents_speed",
    "agents_track_id",
    "agents_label",
    "agents_cell",
    "agents_cell_rank",
    "history",
    "history_avail",
    "targets",
    "targets_yaw",
    "targets_avail",
    "states",
    "states_avail",
    "agents_selected",
)
SCALAR_KEYS = ("sample_id", "scene_index", "frame_index", "timestamp")


class AgentSelection:
    """The matching agents of a query, per sample, as flat arrays (CSR): sorted sample ids, each one's first
    position in ``agents``, and the agent indices. No Python object per sample, so a selection over tens of
    millions of agent rows costs ~2 bytes an agent and ~16 a sample, shared by DataLoader workers."""

    def __init__(self, sample_ids: np.ndarray, starts: np.ndarray, agents: np.ndarray) -> None:
        self.sample_ids, self.starts, self.agents = sample_ids, starts, agents

    @classmethod
    def of(cls, lf: pl.LazyFrame) -> AgentSelection:
        df = lf.select("sample_id", "agent_index").collect().sort("sample_id", "agent_index")
        sid = df["sample_id"].to_numpy().astype(np.int64)
        first = np.ones(sid.size, dtype=bool)
        first[1:] = sid[1:] != sid[:-1]
        starts = np.flatnonzero(first)
        return cls(
            sid[starts], np.append(starts, sid.size).astype(np.int64), df["agent_index"].to_numpy().astype(np.int16)
        )

    def mask(self, sample_id: int, n_agents: int) -> np.ndarray:
        """(n_agents,) bool: the sample's matching agents."""
        m = np.zeros(n_agents, dtype=bool)
        k = int(np.searchsorted(self.sample_ids, sample_id))
        if k < self.sample_ids.size and self.sample_ids[k] == sample_id:
            idx = self.agents[self.starts[k] : self.starts[k + 1]]
            m[idx[idx < n_agents]] = True
        return m


class ShardDataset(torch.utils.data.Dataset):
    """Map-style dataset over one source and noise setting of a built catalog.

    ``inputs``: ``trackfree`` | ``trackbased`` | ``hybrid`` (CONTRACT.md); ``compact=True`` (any of them) returns
    ``map``, the label stack's ``label_blocks`` (uint8; uint16 ones as int32) with their ``label_block_numbers``
    and, track-based, ``box_vectors`` instead of the dense
    ``image``, for :class:`lyftprep.torch.models.InputComposer` to compose on the model's device (the models do it
    when a batch has no ``image``). ``sample_ids`` restricts to given samples (intersected with ``query``).
    ``reads`` (an object-store cache): ``"auto"`` reads a sample whose shard is not local as byte ranges of the
    remote object (random access, ``ds[i]``: a few kB a sample) until :meth:`epoch_sampler` is called, which
    switches to fetching whole shards ahead of the readers (a pass over whole shards); ``"ranged"`` /
    ``"whole"`` fix one (:class:`~lyftprep.shards.samples.SampleReader`).
    """

    def __init__(
        self,
        catalog,
        source: str | None = None,
        noise: str = "none",
        inputs: str = "trackfree",
        query: str | None = None,
        compact: bool = False,
        subsets: Mapping[str, str] | None = None,
        with_map: bool = True,
        sample_ids: Sequence[int] | np.ndarray | None = None,
        reads: str = "auto",
    ) -> None:
        if reads not in ("auto", "ranged", "whole"):
            raise ValueError(f"ShardDataset: reads={reads!r}, expected 'auto', 'ranged' or 'whole'")
        self.query = query
        self._reads = reads
        self._selected: AgentSelection | None = None
        keep = None if sample_ids is None else np.asarray(sample_ids, dtype=np.int64)
        if query is not None:
            self._selected = AgentSelection.of(catalog.query_lazy(query, source, noise))
            chosen = self._selected.sample_ids
            keep = chosen if keep is None else np.intersect1d(keep, chosen)
        self._subsets = {
            name: AgentSelection.of(catalog.query_lazy(expr, source, noise)) for name, expr in (subsets or {}).items()
        }
        self.reader = SampleReader(
            catalog,
            source,
            noise,
            inputs=inputs,
            compact=compact,
            with_map=with_map,
            sample_ids=keep,
            reads="whole" if reads == "whole" else "ranged",
        )
        self.source, self.noise, self.inputs, self.compact = self.reader.source, noise, inputs, compact
        self.params = self.reader.params
        self._catalog = catalog  # for epoch_sampler, in this process only (never pickled into workers)
        self._storage = catalog.fs  # travels to workers (the reader's fetches use this same object)

    def connect(self) -> None:
        """Open this process's client of a remote cache now (s3fs's: ~1 s of CPU on its first request), not at the
        first fetch of a worker, where its batch (and the loader) waits for it; ``ShardLoader`` workers call it
        before they report ready. Nothing on a local cache."""
        self._storage.connect()

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_catalog"} | {"_catalog": None}

    def epoch_sampler(
        self,
        batch_size: int,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        uneven: str = "pad",
        order: str = "auto",
        window: int | None = None,
        ahead: int = 4,
    ):
        """The sampler a training loop should use for this dataset (an :class:`~lyftprep.torch.EpochSampler`).

        ``order="auto"``: on a local cache, or from a bucket whose shards this dataset reads all fit the local
        cache's bound, the uniform shuffle; from a bucket bigger than that bound, ``shard_blocks`` with the
        largest ``window`` that keeps the window, the prefetched files and a download in flight within the bound
        (:func:`lyftprep.cache.prefetch.shard_window`), so each shard is fetched once per epoch. From a bucket it
        comes wrapped in a :class:`~lyftprep.cache.prefetch.PrefetchSampler` (``ahead`` files ahead of the
        readers; call its ``stop()`` at the end), which passes ``set_epoch`` / ``state_dict`` / … through. With
        ``reads="auto"`` the dataset then fetches whole shards (call it before handing the dataset to workers)."""
        from lyftprep.cache import prefetch
        from lyftprep.torch.sampler import ORDERS, EpochSampler

        catalog = self._catalog
        if catalog is None:
            raise RuntimeError("ShardDataset.epoch_sampler: call it in the process that made the dataset")
        if order not in ("auto", *ORDERS):
            raise ValueError(f"epoch_sampler: order={order!r}, expected 'auto' or one of {ORDERS}")
        if order != "uniform" and shuffle and window is None:
            window = prefetch.shard_window(self, catalog, ahead)
        if order == "auto":
            order = "shard_blocks" if window is not None else "uniform"
        kw = dict(batch_size=batch_size, shuffle=shuffle, seed=seed, rank=rank, world_size=world_size, uneven=uneven)
        if order == "shard_blocks":
            shards = prefetch.shards_of(self, catalog)
            sampler = EpochSampler(len(self), order=order, shards=shards, window=window, **kw)
        else:
            sampler = EpochSampler(len(self), **kw)
        if catalog.shard_fetch is None:
            return sampler
        if self._reads == "auto":
            self.reader.use_whole_shards()
        return prefetch.PrefetchSampler(sampler, self, catalog, ahead=ahead)

    def __len__(self) -> int:
        return len(self.reader)

    @property
    def sample_ids(self) -> np.ndarray:
        return self.reader.sample_ids

    @property
    def subset_names(self) -> list[str]:
        return list(self._subsets)

    def _mask(self, selection: AgentSelection, sample_id: int, n_agents: int) -> torch.Tensor:
        return torch.from_numpy(selection.mask(sample_id, n_agents))

    def __getitem__(self, i: int) -> dict:
        return self.get(i)

    def buffer_layout(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """key → (shape, dtype) of the big arrays :meth:`get` can write into caller buffers (``image``, or
        ``map`` in the compact form; :meth:`SampleReader.buffer_layout`)."""
        return self.reader.buffer_layout()

    def get(self, i: int, image_out: np.ndarray | None = None, buffers: Mapping[str, np.ndarray] | None = None) -> dict:
        """Sample ``i`` as tensors; ``image_out`` / ``buffers`` (see :meth:`buffer_layout`) receive the big arrays
        instead of fresh allocations (a loader's preallocated slot: no page faults, no copy)."""
        s = self.reader.read(i, image_out=image_out, buffers=buffers)
        out: dict = {}
        for k, v in s.items():
            if k == "label_blocks" and v.dtype == np.uint16:
                v = v.astype(np.int32)  # torch's uint16 support is partial; int32 gathers everywhere
            elif isinstance(v, np.ndarray) and not v.flags.writeable:
                v = v.copy()  # views of a decode buffer; torch wants writable memory
            out[k] = torch.from_numpy(v) if isinstance(v, np.ndarray) else torch.tensor(v)
        n = int(s["agents_xy"].shape[0])
        sid = int(s["sample_id"])
        if self._selected is not None:
            out["agents_selected"] = self._mask(self._selected, sid, n)
        for name, table in self._subsets.items():
            out[f"subset_{name}"] = self._mask(table, sid, n)
        return out


def _pad_agents(values: list[torch.Tensor], n: int) -> torch.Tensor:
    first = values[0]
    out = torch.zeros((len(values), n, *first.shape[1:]), dtype=first.dtype)
    for b, v in enumerate(values):
        out[b, : v.shape[0]] = v
    return out


# compact label blocks: (n, 16, 16) blocks and their (n,) numbers, padded to the batch's largest n; a padding
# number of -1 tells compose_labels to drop the (zero) block there
_BLOCK_PADDING = {"label_blocks": 0, "label_block_numbers": -1}


def _pad_blocks(values: list[torch.Tensor], fill: int) -> torch.Tensor:
    dtype = values[0].dtype if len({v.dtype for v in values}) == 1 else torch.int32  # uint8 with int32 (uint16)
    n = max(int(v.shape[0]) for v in values)
    out = torch.full((len(values), n, *values[0].shape[1:]), fill, dtype=dtype)
    for b, v in enumerate(values):
        out[b, : v.shape[0]] = v
    return out


def collate(batch: list[dict]) -> dict:
    """Stack a list of samples: fixed-shape tensors stacked, agent-axis tensors zero-padded to the batch's
    largest ``A`` with ``agents_mask`` (B, A) marking real agents; compact ``box_vectors`` padded on the slot axis
    (slot numbers beyond a sample's own never occur in its labels, so the padding is never gathered), compact
    ``label_blocks`` / ``label_block_numbers`` to the batch's most blocks (numbers -1: padding)."""
    if not batch:
        raise ValueError("collate: empty batch")
    n_agents = [int(s["agents_xy"].shape[0]) for s in batch]
    a_max = max(n_agents)
    out: dict = {}
    agent_keys = set(AGENT_KEYS) | {k for k in batch[0] if k.startswith("subset_")}
    for key in batch[0]:
        values = [s[key] for s in batch]
        if key in agent_keys:
            out[key] = _pad_agents(values, a_max)
        elif key == "box_vectors":
            slots = max(v.shape[1] for v in values)
            padded = torch.zeros((len(values), values[0].shape[0], slots, 2), dtype=values[0].dtype)
            for b, v in enumerate(values):
                padded[b, :, : v.shape[1]] = v
            out[key] = padded
        elif key in _BLOCK_PADDING:
            out[key] = _pad_blocks(values, _BLOCK_PADDING[key])
        else:
            out[key] = torch.stack(values)
    mask = torch.zeros((len(batch), a_max), dtype=torch.bool)
    for b, n in enumerate(n_agents):
        mask[b, :n] = True
    out["agents_mask"] = mask
    return out
