"""Tools beside the library: audits, benchmarks and checks a user runs by hand (not tests, not the protocol)."""
