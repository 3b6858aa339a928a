"""ClearField's benchmarks (`make bench`): numbers to read, not tests to pass."""
