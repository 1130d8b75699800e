"""Pictures: city maps with flows, KPI panels, learning curves, comparison bars (matplotlib)."""
