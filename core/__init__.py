"""The ground floor: the config schema and loader, process-group helpers, atomic writes (no model, no data)."""
