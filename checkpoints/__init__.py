"""Checkpoints (checkpoints/state.py) and the export format for inference packages (checkpoints/export.py)."""

from checkpoints.export import load_exported, read_export_config, write_export

__all__ = ["load_exported", "read_export_config", "write_export"]
