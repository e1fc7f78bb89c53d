"""The MCAP voyage recorder, its reader, and the replay of a recording through the pipeline
(docs/dashboards.md)."""
