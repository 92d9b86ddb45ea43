"""The report's Robot Controller: an FSM over item assessment, random goals and navigation."""
