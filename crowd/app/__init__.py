"""The command line, the demo window, offscreen rendering, benchmarks and pictures."""
