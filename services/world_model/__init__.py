"""The fleet's shared world model process; its algorithms (fusion, camera model, pose history)
are the pure library services.mapping."""
