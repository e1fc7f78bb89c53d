"""Views of a running runtime for people: the Foxglove live view (WebSocket) and the crew web page,
served by one process that only subscribes to the runtime's zenoh topics (docs/dashboards.md)."""
