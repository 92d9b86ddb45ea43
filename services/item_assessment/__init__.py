"""The report's Item Assessment service: camera geometry picks the nearest worthwhile item."""
