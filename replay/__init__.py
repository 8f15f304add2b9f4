"""replay: log readers and writers, stream alignment, the session pipeline, the simulator and the CLI."""
