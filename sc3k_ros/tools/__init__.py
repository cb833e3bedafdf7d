"""Tools around the node: the demo, the benchmark's node part, and the harness that starts a
node process and talks to it over DDS (demo, benchmark, tests)."""
