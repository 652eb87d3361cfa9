"""Zenoh beacons, reference and telemetry: messages, key expressions, sessions and topology."""
