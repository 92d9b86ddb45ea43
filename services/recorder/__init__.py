"""The mission recorder: everything on the bus worth seeing, as a rerun recording on sim time."""
