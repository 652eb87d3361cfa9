"""Nonlinear balancing-car physics, sensor models and emulated CAN nodes."""
