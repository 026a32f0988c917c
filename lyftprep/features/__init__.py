"""lyftprep.features."""
