"""Pure navigation algorithms (the Nav2 and AMCL stand-ins): costmap, planner, path follower,
progress checking, the navigator state machine and the scan-to-map localiser. No bus, no rendering."""
