"""Built-in scenarios (JSON files in this package)."""
