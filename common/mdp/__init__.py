"""The course's foundations, a room of their own: exact planning and tabular learning. More: docs/modules.md."""
