"""The schema docs are generated from the declarations and must match them."""

from __future__ import annotations

from lyftprep.schemas import doc
from lyftprep.schemas.shards import AGENT_INDEX, ARRAY_GROUPS, SAMPLE_INDEX


def test_readme_field_tables_are_current():
    text = doc.readme_path().read_text()
    assert doc.current_section(text) == doc.generated_section(), "run: python -m lyftprep.schemas.doc --write"


def test_contract_index_columns_are_declared():
    for col in ("scene_index", "frame_index", "timestamp"):
        assert col in SAMPLE_INDEX.names
    for col in ("track_id", "label", "speed_mps", "nn_dist_m", "cell_row", "cell_col", "future_steps"):
        assert col in AGENT_INDEX.names
    assert set(ARRAY_GROUPS) == {"static", "identity", "detections"}
