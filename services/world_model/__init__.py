"""The fleet's shared world model: fused item map, claims arbiter and camera coverage."""
