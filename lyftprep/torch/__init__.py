"""lyftprep.torch."""
