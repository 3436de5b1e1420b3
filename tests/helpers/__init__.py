"""Test code shared by several test files (stand-in models, subprocess harness, data)."""
