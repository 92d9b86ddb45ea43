"""The Robot Position service: map-frame pose from odometry, kept honest by scan-to-map registration."""
