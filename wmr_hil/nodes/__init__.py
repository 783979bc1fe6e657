"""One module per process: thin loops of decode -> math -> act -> publish."""
