"""The bench tools of ``dualbeacon car``: a car on its bus, its checks, calibrations and motor test."""
