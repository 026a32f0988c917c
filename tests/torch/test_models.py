"""Models: compact → dense composition equals the reader's image (all three inputs, uint8 and uint16 labels),
output shapes, the hybrid's agent grid, the ResNet-50 backbone's geometry, and tiny-backbone models overfitting a
handful of samples."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lyftprep.features.compose import compose_displacement
from lyftprep.features.label_blocks import to_blocks
from lyftprep.shards.samples import occupancy_u8
from lyftprep.torch import (
    DisplacementComposer,
    InputComposer,
    LaplaceTargets,
    ModelSpec,
    ShardDataset,
    build_model,
    collate,
    gather_agents,
    prediction_loss,
)
from lyftprep.torch.models import ResNet50Backbone, input_channels
from tests.torch.conftest import NOISY


def _spec(cat, inputs, **kw):
    p = cat.config.features
    return ModelSpec(
        inputs=inputs,
        backbone="tiny",
        history_steps=p.history_steps,
        future_steps=p.future_steps,
        output_grid=p.output_grid,
        **kw,
    )


@pytest.mark.parametrize("inputs", ["trackfree", "trackbased", "hybrid"])
@pytest.mark.parametrize("noise", ["none", NOISY])
def test_compact_composition_equals_the_dense_image(small_catalog, inputs, noise):
    dense = ShardDataset(small_catalog, "syn", noise, inputs=inputs)
    compact = ShardDataset(small_catalog, "syn", noise, inputs=inputs, compact=True)
    idx = list(range(0, len(dense), 3))
    bd = collate([dense[i] for i in idx])
    bc = collate([compact[i] for i in idx])
    assert "image" not in bc and bc["label_blocks"].dtype == torch.uint8 and bc["map"].dtype == torch.uint8
    assert ("box_vectors" in bc) == (inputs == "trackbased")
    p = small_catalog.config.features.history_steps
    blocks, numbers = bc["label_blocks"], bc["label_block_numbers"]
    img = InputComposer(inputs, p)(bc["map"], blocks, numbers, bc.get("box_vectors"))
    assert img.dtype == bd["image"].dtype and img.shape == bd["image"].shape
    assert torch.equal(img, bd["image"])  # bit for bit
    if inputs == "trackbased":
        assert bool(bd["image"][:, 4:].abs().sum() > 0), "the samples should hold some displacement"
        old_name = DisplacementComposer(p)(bc["map"], blocks, numbers, bc["box_vectors"])
        assert torch.equal(old_name, img)
    else:
        assert bool((bd["image"][:, 3:] == 255).any()), "the samples should hold some occupancy"
    # and through the model: both forms give the same network input
    model = build_model(_spec(small_catalog, inputs))
    assert torch.equal(model.image(bc), model.image(bd))


def _shipped(labels: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """A stack as ShardDataset ships it: (1, n, 16, 16) blocks (int32 for uint16 labels) and (1, n) numbers."""
    numbers, blocks = to_blocks(labels)
    wide = labels.dtype == np.uint16
    return torch.from_numpy(blocks.astype(np.int32) if wide else blocks)[None], torch.from_numpy(numbers)[None]


def _wide_labels(p: int, h: int, w: int) -> np.ndarray:
    """uint16 label rasters with slots beyond 255 (a shard with > 255 boxes in a sample's window)."""
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 300, size=(p, h, w)).astype(np.uint16)
    labels[rng.random((p, h, w)) < 0.5] = 0
    labels[:, 0, :3] = [256, 257, 299]  # 256 ≡ 0 and 257 ≡ 1 modulo 256: a truncation would show
    return labels


@pytest.mark.parametrize("inputs", ["trackfree", "trackbased", "hybrid"])
def test_compact_composition_with_uint16_labels(inputs):
    """The reader's own dense composition of uint16 labels (occupancy_u8, compose_displacement, map / 255) equals
    the composer's on the int32 label blocks ShardDataset ships for them."""
    p, h, w = 4, 6, 5
    labels = _wide_labels(p, h, w)
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, size=(3, h, w), dtype=np.uint8)
    vectors = rng.normal(size=(p, 300, 2)).astype(np.float32)
    vectors[:, 0] = 0.0
    if inputs == "trackbased":
        dense = np.empty((4 + 2 * (p - 1), h, w), dtype=np.float32)
        np.multiply(rgb, np.float32(1 / 255), out=dense[:3])
        np.not_equal(labels[0], 0, out=dense[3], casting="unsafe")
        compose_displacement(labels, vectors, out=dense[4:])
    else:
        dense = np.empty((3 + p, h, w), dtype=np.uint8)
        dense[:3] = rgb
        occupancy_u8(labels, dense[3:])
    blocks, numbers = _shipped(labels)
    assert blocks.dtype == torch.int32  # ShardDataset's dtype for uint16 label blocks
    vec = torch.from_numpy(vectors)[None] if inputs == "trackbased" else None
    img = InputComposer(inputs, p)(torch.from_numpy(rgb)[None], blocks, numbers, vec)
    assert img.dtype == torch.from_numpy(dense).dtype
    assert torch.equal(img[0], torch.from_numpy(dense))


def test_displacement_composer_with_uint16_labels():
    labels = np.array([[[0, 300], [2, 1]], [[300, 0], [1, 2]]], dtype=np.uint16)  # (P=2, 2, 2)
    vec = torch.zeros(1, 2, 301, 2)
    vec[0, 1, 300] = torch.tensor([1.5, -2.0])
    vec[0, 1, 1] = torch.tensor([0.25, 0.5])
    vec[0, 1, 2] = torch.tensor([-1.0, 3.0])
    img = DisplacementComposer(2)(torch.zeros(1, 3, 2, 2, dtype=torch.uint8), *_shipped(labels), vec)
    assert img[0, 3].tolist() == [[0.0, 1.0], [1.0, 1.0]]
    assert img[0, 4].tolist() == [[1.5, 0.0], [0.25, -1.0]]
    assert img[0, 5].tolist() == [[-2.0, 0.0], [0.5, 3.0]]


@pytest.mark.parametrize("inputs", ["trackfree", "trackbased", "hybrid"])
def test_output_shape(small_catalog, inputs):
    ds = ShardDataset(small_catalog, "syn", "none", inputs=inputs, compact=True)
    b = collate([ds[i] for i in range(3)])
    spec = _spec(small_catalog, inputs)
    out = build_model(spec)(b)
    s, f = spec.output_grid, spec.future_steps
    assert out.shape == (3, f, 4, s, s)
    agents = gather_agents(out, b["agents_cell"])
    assert agents.shape == (3, b["agents_mask"].shape[1], f, 4)
    r, c = (int(v) for v in b["agents_cell"][0, 0])
    assert torch.equal(agents[0, 0], out[0, :, :, r, c])


def test_hybrid_embeddings_sit_at_owner_cells_only(small_catalog):
    ds = ShardDataset(small_catalog, "syn", "none", inputs="hybrid")
    b = collate([ds[i] for i in range(10, 14)])
    b["agents_cell_rank"][0, 0] = 1  # pretend agent 0 of sample 0 shares its cell: it gets no embedding
    model = build_model(_spec(small_catalog, "hybrid", lstm_hidden=8))
    grid = model.agent_grid(b, model.spec.output_grid, torch.device("cpu"))
    owners = b["agents_mask"] & (b["agents_cell_rank"] == 0)
    nonzero = grid.abs().sum(1) > 0  # (B, S, S)
    expect = torch.zeros_like(nonzero)
    for bi, ai in zip(*torch.nonzero(owners, as_tuple=True)):
        r, c = b["agents_cell"][bi, ai]
        expect[bi, r, c] = True
    assert owners.sum() > 2
    assert torch.equal(nonzero, expect)


def test_resnet50_backbone_geometry():
    net = ResNet50Backbone(input_channels("trackfree", 11))
    n_params = sum(p.numel() for p in net.parameters())
    assert 8e6 < n_params < 14e6  # ResNet-50's stem + stages 1-3 (~8.5 M) + the 1 × 1 laterals
    with torch.no_grad():
        out = net(torch.zeros(1, 14, 64, 64))
    assert out.shape == (1, 1024, 16, 16)  # stride 4: a 512² input gives 128 × 128 × 1024


@pytest.mark.slow
@pytest.mark.parametrize("inputs", ["trackfree", "trackbased", "hybrid"])
def test_tiny_models_overfit_a_few_samples(small_catalog, inputs):
    """The loss on 4 samples falls at least 10× (typically in 60-100 Adam steps, a few seconds)."""
    ds = ShardDataset(small_catalog, "syn", "none", inputs=inputs, compact=True)
    b = collate([ds[i] for i in (10, 30, 50, 70)])
    assert int(b["agents_mask"].sum()) >= 8
    torch.manual_seed(0)
    model = build_model(_spec(small_catalog, inputs, width=16, blocks=1, head_channels=64, lstm_hidden=16))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    targets = LaplaceTargets()
    first = best = None
    for _ in range(200):
        loss = prediction_loss(gather_agents(model(b), b["agents_cell"]), b, targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        value = float(loss.detach())
        first = value if first is None else first
        best = value if best is None else min(best, value)
        if best <= first / 10:
            break
    assert best <= first / 10, f"loss {first:.3f} → {best:.3f} only"
