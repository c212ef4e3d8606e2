"""Simulated and hardware environments (the dual-arm surgical scene and its task suites)."""
