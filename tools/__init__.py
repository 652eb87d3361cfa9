"""Command-line tools: CLI, launcher, recorder, replay and report."""
