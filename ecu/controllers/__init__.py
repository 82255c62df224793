"""The controllers the ECU can run, selected by name."""
