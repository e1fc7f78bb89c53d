"""The autopilot feed: OBSTACLE_DISTANCE sectors, the MAVLink bridge process, message signing."""
