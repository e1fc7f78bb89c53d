"""The multi-process runtime: process table, supervisor, shared-memory rings, health, lifecycle."""
