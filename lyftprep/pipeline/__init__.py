"""lyftprep.pipeline."""
