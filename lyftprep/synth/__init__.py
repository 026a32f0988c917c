"""lyftprep.synth."""
