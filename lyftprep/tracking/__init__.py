"""lyftprep.tracking."""
