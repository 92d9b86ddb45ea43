"""The report's Random Goal service: a random search goal 1-1.5 m away, toward open space."""
