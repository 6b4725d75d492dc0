"""Gait: configuration, transition states, phases and sequences."""
