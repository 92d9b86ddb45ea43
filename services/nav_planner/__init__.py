"""The Nav2 stand-in: NavigateToPose over the bus (costmap, planner, controller, recoveries)."""
