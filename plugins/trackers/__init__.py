"""Trackers: follow people across frames."""
