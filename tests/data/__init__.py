"""Dataset adapter tests on real frames (tests/fixtures/real)."""
